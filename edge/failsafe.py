"""The edge's safety rules as plain logic on the edge's own monotonic clock (no I/O here).

The relay feeds observations in (state datagrams, pilot heartbeats and liveliness, the link's
silence) and carries out the actions that come back (hover, land), announcing each with an event.
Keeping the rules free of sockets lets every one of them be tested exhaustively and quickly; the
integration tests then show the same rules acting on real processes.

Every rule is configurable and can be switched off with a zero (or a negative) threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# The pilot-loss rule and its vocabulary are shared with the simulator node (same semantics);
# re-exported here so the relay and its tests keep importing them from the edge.
from shared.failsafe import (
    OPERATOR_HOVER_S,
    OPERATOR_LAND_S,
    PILOT_HOVER_S,
    PILOT_LAND_S,
    Action,
    OperatorLoss,
    PilotLoss,
    PilotWatch,
    Verdict,
)
from shared.grid import EDGE_CEILING_MARGIN_CM, HEIGHT_MAX_CM

__all__ = [
    "Action",
    "DistanceEstimate",
    "FailsafeConfig",
    "Failsafes",
    "PilotWatch",
    "Verdict",
    "bound_rc",
]


@dataclass
class FailsafeConfig:
    """Thresholds (0 or less switches a rule off). Units in the names."""

    #: Largest |stick| relayed; bigger rc vectors are scaled down as a whole (same direction).
    rc_max: int = 100
    #: No pilot heartbeat, or no pilot liveliness, for this long while flying: hover.
    pilot_hover_s: float = PILOT_HOVER_S
    #: ... and for this long (from the same moment): land.
    pilot_land_s: float = PILOT_LAND_S
    #: While an operator holds the latch: its liveliness (the console's token) gone this long: hover.
    operator_hover_s: float = OPERATOR_HOVER_S
    #: ... and this long: land (time to reopen a console that crashed).
    operator_land_s: float = OPERATOR_LAND_S
    #: Battery at or below this while flying: land.
    battery_land_pct: float = 15.0
    #: Pre-flight: battery must be above this to take off.
    preflight_battery_pct: float = 25.0
    #: Pre-flight: the hotter of the Tello's two temperatures must be below this (deg C).
    preflight_max_temp_c: float = 85.0
    #: Pre-flight: state must be this fresh (s) ...
    preflight_state_age_s: float = 1.0
    #: ... and video this fresh, unless require_video is off (s).
    preflight_video_age_s: float = 2.0
    #: Pre-flight: no takeoff without fresh video (the edge sets it from its own video switch).
    require_video: bool = True
    #: Height envelope from h (barometric/vision height, cm): above it, hover and refuse climbs.
    max_height_cm: float = HEIGHT_MAX_CM + EDGE_CEILING_MARGIN_CM
    #: Longest flight (s): then land.
    max_flight_s: float = 600.0
    #: Collision: |acceleration| departing from 1 g by more than this (milli-g) ...
    collision_accel_mg: float = 900.0
    #: ... or a tilt beyond this (deg); the Tello reports no collision of its own.
    collision_tilt_deg: float = 40.0
    #: No state datagram for this long: the drone link is silent (s).
    link_timeout_s: float = 1.0
    #: Send a keep-alive when nothing was sent for this long while flying (the Tello lands at 15 s).
    keepalive_s: float = 5.0


class Failsafes:
    """The in-flight rules. Call :meth:`takeoff`/:meth:`landed` on those transitions."""

    def __init__(self, config: FailsafeConfig | None = None) -> None:
        self.config = config or FailsafeConfig()
        c = self.config
        # The edge counts from take-off (require_seen off): a flying drone with no pilot at all,
        # e.g. under a restarted edge, is landed.
        self.pilot_loss = PilotLoss(c.pilot_hover_s, c.pilot_land_s, require_seen=False)
        self.operator_loss = OperatorLoss(c.operator_hover_s, c.operator_land_s)
        self.flying = False
        self.takeoff_at = 0.0
        self._battery_fired = False
        self._time_fired = False
        self._above_ceiling = False
        self._last_collision = -math.inf
        # Unknown until the first datagram: the link is "up" from its first state, not before.
        self.link_silent = True
        self._link_seen = False

    # ------------------------------------------------------------ transitions

    def takeoff(self, now: float) -> None:
        self.flying = True
        self.takeoff_at = now
        self.pilot_loss.takeoff(now)
        self._battery_fired = False
        self._time_fired = False
        self._above_ceiling = False

    def landed(self) -> None:
        self.flying = False
        self.pilot_loss.landed()

    @property
    def pilot(self) -> PilotWatch:
        """The pilot's heartbeat and liveliness, fed by the relay."""
        return self.pilot_loss.watch

    @property
    def above_ceiling(self) -> bool:
        return self._above_ceiling

    # ------------------------------------------------------------ periodic rules

    def tick(self, now: float, pilot_in_command: bool, state_age_s: float) -> Verdict:
        """Pilot presence, flight time and link silence; ``pilot_in_command`` is false while an
        operator holds the latch (then the pilot's absence is not a reason to stop the operator)."""
        c = self.config
        v = Verdict()
        # Link silence is reported whether flying or not: it is the first thing an operator needs.
        if c.link_timeout_s > 0:
            silent = state_age_s > c.link_timeout_s
            if silent and not self.link_silent and self._link_seen:
                v.add("link_lost", f"drone link silent: no state for {state_age_s:.1f} s; still trying")
            elif not silent and self.link_silent:
                v.add(
                    "link_up",
                    "drone link back: state arriving again" if self._link_seen else "drone state arriving",
                )
                self._link_seen = True
            self.link_silent = silent
        self.operator_loss.follow(now, self.flying, not pilot_in_command)
        if not self.flying:
            return v
        self.pilot_loss.tick(now, pilot_in_command, v)
        self.operator_loss.tick(now, True, v)
        if c.max_flight_s > 0 and not self._time_fired and now - self.takeoff_at >= c.max_flight_s:
            self._time_fired = True
            v.escalate(Action.LAND)
            v.add("land", f"maximum flight time {c.max_flight_s:.0f} s reached -> land", "flight_time")
        return v

    def pilot_missing(self, now: float) -> bool:
        """True when the pilot is past the hover threshold (the relay refuses nothing for it)."""
        return self.pilot_loss.missing(now)

    # ------------------------------------------------------------ per-state rules

    def on_state(
        self,
        now: float,
        battery_pct: float,
        height_cm: float,
        pitch_deg: float,
        roll_deg: float,
        accel_mg: tuple[float, float, float] | None,
    ) -> Verdict:
        c = self.config
        v = Verdict()
        if not self.flying:
            return v
        if c.battery_land_pct > 0 and battery_pct <= c.battery_land_pct and not self._battery_fired:
            self._battery_fired = True
            v.escalate(Action.LAND)
            v.add("land", f"battery {battery_pct:.0f} % <= {c.battery_land_pct:.0f} % -> land", "battery")
        if c.max_height_cm > 0:
            above = height_cm > c.max_height_cm
            if above and not self._above_ceiling:
                v.escalate(Action.HOVER)
                v.add(
                    "hover",
                    f"height {height_cm:.0f} cm above the {c.max_height_cm:.0f} cm envelope -> hover",
                    "envelope",
                )
            self._above_ceiling = above
        hit = self._collision(pitch_deg, roll_deg, accel_mg)
        if hit and now - self._last_collision > 1.0:
            self._last_collision = now
            v.escalate(Action.HOVER)
            v.add("collision", f"{hit} -> hover", "collision")
        return v

    def _collision(
        self, pitch_deg: float, roll_deg: float, accel_mg: tuple[float, float, float] | None
    ) -> str | None:
        c = self.config
        if c.collision_tilt_deg > 0:
            tilt = max(abs(pitch_deg), abs(roll_deg))
            if tilt > c.collision_tilt_deg:
                return f"suspected collision: tilt {tilt:.0f} deg > {c.collision_tilt_deg:.0f} deg"
        if c.collision_accel_mg > 0 and accel_mg is not None:
            mag = math.sqrt(sum(a * a for a in accel_mg))
            dev = abs(mag - 1000.0)
            if dev > c.collision_accel_mg:
                return f"suspected collision: acceleration {mag:.0f} mg departs from 1 g by {dev:.0f} mg"
        return None

    # ------------------------------------------------------------ before takeoff

    def preflight(
        self,
        battery_pct: float | None,
        temp_high_c: float | None,
        state_age_s: float,
        video_age_s: float,
    ) -> list[str]:
        """Reasons not to take off (empty: go)."""
        c = self.config
        why: list[str] = []
        if state_age_s > c.preflight_state_age_s:
            why.append(f"no state from the drone for {state_age_s:.1f} s")
        if battery_pct is None:
            why.append("battery unknown")
        elif battery_pct <= c.preflight_battery_pct:
            why.append(f"battery {battery_pct:.0f} % <= floor {c.preflight_battery_pct:.0f} %")
        if temp_high_c is not None and c.preflight_max_temp_c > 0 and temp_high_c >= c.preflight_max_temp_c:
            why.append(f"temperature {temp_high_c:.0f} C >= {c.preflight_max_temp_c:.0f} C")
        if c.require_video and video_age_s > c.preflight_video_age_s:
            why.append(f"no video frame for {video_age_s:.1f} s")
        return why


def bound_rc(lr: int, fb: int, ud: int, yaw: int, rc_max: int) -> tuple[tuple[int, int, int, int], bool]:
    """Scale an rc vector so no stick exceeds ``rc_max``, keeping its direction (not a different
    manoeuvre, only a slower one). Returns the sticks and whether they were scaled."""
    sticks = (lr, fb, ud, yaw)
    peak = max(abs(s) for s in sticks)
    if rc_max <= 0 or peak <= rc_max:
        return sticks, False
    k = rc_max / peak
    scaled = tuple(int(math.copysign(math.floor(abs(s) * k + 1e-9), s)) for s in sticks)
    return (scaled[0], scaled[1], scaled[2], scaled[3]), True


@dataclass
class DistanceEstimate:
    """Distance flown on the real drone, which reports no pose: an *estimate* from integrated
    horizontal velocity (state) and, separately, the sum of acknowledged moves."""

    integrated_m: float = 0.0
    acknowledged_m: float = 0.0
    #: Dead-reckoned position (m) from take-off, world axes of the take-off heading's frame as the
    #: simulator's (x at yaw 0, y to its left; yaw positive clockwise seen from above): an estimate
    #: that drifts, for the console's path trace only.
    x_m: float = 0.0
    y_m: float = 0.0
    _last_t: float | None = None

    def on_velocity(
        self, now: float, vx_cm_s: float, vy_cm_s: float, flying: bool, yaw_deg: float = 0.0
    ) -> None:
        if self._last_t is not None and flying:
            dt = max(
                min(now - self._last_t, 0.5), 0.0
            )  # a gap in the state stream is not flown at full speed
            self.integrated_m += math.hypot(vx_cm_s, vy_cm_s) / 100.0 * dt
            psi = math.radians(-yaw_deg)
            c, s = math.cos(psi), math.sin(psi)
            self.x_m += (c * vx_cm_s - s * vy_cm_s) / 100.0 * dt
            self.y_m += (s * vx_cm_s + c * vy_cm_s) / 100.0 * dt
        self._last_t = now

    def on_move(self, horizontal_cm: float) -> None:
        self.acknowledged_m += abs(horizontal_cm) / 100.0
