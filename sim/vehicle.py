"""A kinematic Tello-like vehicle that obeys the shared command contract as the drone does.

Frames and units: world metres, x east, y north, z up; yaw in degrees clockwise seen from above
(the Tello's ``cw``), 0 = facing +x; body frame x forward, y left, z up. Commands are in Tello
terms (cm, deg, sticks -100..100).

Model (constants in :class:`VehicleConfig`):
- velocity follows its set point with a first-order lag (``tau_vel_s`` = 0.25 s), the yaw rate
  with ``tau_yaw_s`` = 0.15 s; moves and ``go`` ease into their target (``tau_pos_s``);
- ``rc`` sets body velocities (RcCalibration: cm/s and deg/s per stick unit) for ``ttl_ms``,
  after which the vehicle hovers (the dead-man rule, event ``hover``, cause ``rc_ttl``);
- SDK moves at ``move_speed_cm_s`` (the Tello's ``speed``, default 100 cm/s), turns at
  ``yaw_speed_deg_s``; ``go`` at its own speed; ``takeoff`` climbs to ``takeoff_m`` (about 1 m);
  ``land`` descends to the ground; ``stop`` hovers; ``emergency`` cuts the motors (it falls);
- refusals in the Tello's words (``error Not flying``) with their typed cause
  (``shared.events``), plus ``busy`` while a move is running (the Tello executes one SDK command at
  a time) and the height envelope; a finished take-off, landing, move, turn or go raises
  ``completed`` naming its command (the Tello's ``ok``), one cut short ``interrupted``;
- 15 s without any command: auto-land (event ``land``, cause ``auto_land``); battery drains
  (faster in flight); at ``battery_land_pct`` it lands by itself;
- collision: the body (10 x 10 x 4 cm plus ``margin_m``) is swept along every motion segment; on
  contact it stops just short, hovers, sets ``collided`` (latched until the next take-off or
  reset) and raises event ``collision``.

The vehicle never touches the network or the renderer: :meth:`apply`, :meth:`step`,
:meth:`teleport_step` and :meth:`state_msg` are the whole interface (the Zenoh node, the Tello
emulator and the Gymnasium env all drive it through them).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

import numpy as np

from shared.events import Cause, EventCode, Note
from shared.grid import HEIGHT_MAX_CM, HEIGHT_MIN_CM, RcCalibration
from shared.messages import (
    MOVE_TURN_OPS,
    Command,
    EmergencyCmd,
    GoCmd,
    LandCmd,
    MoveCmd,
    RcCmd,
    ReleaseCmd,
    State,
    StopCmd,
    TakeoffCmd,
)

#: One vehicle event: what to announce, and the command it answers (None: a situation).
VehicleEvent = tuple[Note, Command | None]

GRAVITY = 9.81


class Sweeper(Protocol):
    """What the vehicle needs from a world (sim.world.World implements it)."""

    def set_inflation(self, x: float, y: float, z: float) -> None: ...

    def sweep(
        self,
        p0: np.ndarray | tuple[float, float, float],
        p1: np.ndarray | tuple[float, float, float],
        ignore_floor: bool = False,
    ) -> float | None: ...

    def ground_below(self, x: float, y: float, z: float) -> float: ...


@dataclass(frozen=True)
class VehicleConfig:
    #: Tello body half extents (m): 10 x 10 x 4 cm.
    half_m: tuple[float, float, float] = (0.05, 0.05, 0.02)
    #: Extra clearance added all round for collision (m).
    margin_m: float = 0.05
    tau_vel_s: float = 0.25
    tau_yaw_s: float = 0.15
    tau_pos_s: float = 0.35
    move_speed_cm_s: float = 100.0
    yaw_speed_deg_s: float = 90.0
    #: Deceleration at the end of an SDK turn (deg/s^2).
    yaw_brake_deg_s2: float = 240.0
    takeoff_m: float = 1.0
    climb_speed_m_s: float = 0.8
    land_speed_m_s: float = 0.5
    #: Height envelope (m above the floor) while flying.
    min_height_m: float = HEIGHT_MIN_CM / 100.0
    max_height_m: float = HEIGHT_MAX_CM / 100.0
    auto_land_s: float = 15.0
    #: Battery drain (% per second) flying and on the ground: ~13 min flight, ~1 h idle.
    drain_flying_pct_s: float = 100.0 / 780.0
    drain_idle_pct_s: float = 100.0 / 3600.0
    battery_takeoff_pct: float = 10.0
    battery_land_pct: float = 5.0
    #: Max tilt shown in telemetry (deg) for full acceleration.
    tilt_per_m_s2_deg: float = 4.0
    rc: RcCalibration = field(default_factory=RcCalibration)

    @property
    def grow_m(self) -> tuple[float, float, float]:
        """Half extents used for the swept test: the body's xy diagonal (any yaw) plus margin."""
        r = math.hypot(self.half_m[0], self.half_m[1]) + self.margin_m
        return (r, r, self.half_m[2] + self.margin_m)


class Phase(Enum):
    LANDED = "landed"
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    LANDING = "landing"
    FALLING = "falling"


@dataclass
class _Task:
    """A running SDK move: a target position (speed in m/s) or a target yaw (speed in deg/s)."""

    label: str
    target: np.ndarray | None
    yaw_target: float | None
    speed: float
    deadline_s: float
    #: The command that started it (answered by ``completed`` or ``interrupted``).
    cmd: Command | None = None


def _refusal(text: str, cause: Cause) -> Note:
    return Note("refused", text, cause)


def wrap_deg(a: float) -> float:
    """Angle in (-180, 180]."""
    a = math.fmod(a + 180.0, 360.0)
    if a <= 0:
        a += 360.0
    return a - 180.0


class Vehicle:
    """The vehicle's state and dynamics. Not thread-safe: drive it from one thread."""

    def __init__(self, world: Sweeper, cfg: VehicleConfig = VehicleConfig()) -> None:
        self.world = world
        self.cfg = cfg
        world.set_inflation(*cfg.grow_m)
        self.events: deque[VehicleEvent] = deque(maxlen=256)
        self._land_cmd: Command | None = None
        self.reset((0.0, 0.0, 0.0), 0.0, flying=False)

    # ------------------------------------------------------------ lifecycle

    def reset(
        self, pos: tuple[float, float, float], yaw_deg: float, flying: bool = True, battery_pct: float = 100.0
    ) -> None:
        """Place the vehicle (hovering at ``pos`` when ``flying``, else on the ground below it)."""
        self.pos = np.array(pos, dtype=np.float64)
        self.yaw_deg = wrap_deg(float(yaw_deg))
        self.vel = np.zeros(3)  # world frame, m/s
        self.acc = np.zeros(3)
        self.yaw_rate = 0.0  # deg/s, cw positive
        self.v_set = np.zeros(3)  # body frame set point, m/s
        self.yaw_rate_set = 0.0
        self.phase = Phase.FLYING if flying else Phase.LANDED
        if not flying:
            self.pos[2] = self._rest_z(self.world.ground_below(self.pos[0], self.pos[1], self.pos[2] + 0.01))
        self.task: _Task | None = None
        self.rc_until_s: float | None = None
        self.t = 0.0
        self.last_cmd_s = 0.0
        self.battery_pct = float(battery_pct)
        self.collided = False
        self.collisions = 0
        self._land_cmd = None
        #: Why the vehicle side began its current landing by itself (State.landing_cause).
        self.landing_cause: Cause | None = None
        self.events.clear()

    def failsafe_land(self, cause: Cause) -> Note | None:
        """Land because a rule says so (not a command): telemetry names ``cause`` until a take-off.
        Returns the refusal, as :meth:`apply` does (on the ground there is nothing to land)."""
        commanded = self.phase == Phase.LANDING  # a land command's descent stays the command's
        why = self.apply(LandCmd())
        if why is None and not commanded:
            self.landing_cause = cause
        return why

    def _event(
        self, code: EventCode, text: str, cause: Cause | None = None, cmd: Command | None = None
    ) -> None:
        self.events.append((Note(code, text, cause), cmd))

    def pop_events(self) -> list[VehicleEvent]:
        """Events since the last call, oldest first: (note, the command it answers or None)."""
        out = list(self.events)
        self.events.clear()
        return out

    # ------------------------------------------------------------ geometry helpers

    @property
    def flying(self) -> bool:
        return self.phase in (Phase.TAKING_OFF, Phase.FLYING, Phase.LANDING)

    @property
    def busy(self) -> bool:
        """True while an SDK command (move, go, takeoff, land) is still being executed."""
        return self.task is not None or self.phase in (Phase.TAKING_OFF, Phase.LANDING)

    def ground_m(self) -> float:
        return self.world.ground_below(self.pos[0], self.pos[1], self.pos[2] + 1e-3)

    def _rest_z(self, ground: float) -> float:
        """Where the body's centre rests on a surface: on the floor at 0, on an obstacle just
        above its grown top (so the next take-off does not start inside that box)."""
        return ground if ground <= 1e-6 else ground + self.cfg.grow_m[2] + 0.002

    def height_m(self) -> float:
        """Height above the floor (the Tello's ``h`` is relative to the take-off point: the floor)."""
        return float(self.pos[2])

    def body_to_world(self, v: np.ndarray | tuple[float, float, float]) -> np.ndarray:
        psi = math.radians(-self.yaw_deg)
        c, s = math.cos(psi), math.sin(psi)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])

    def world_to_body(self, v: np.ndarray) -> np.ndarray:
        psi = math.radians(-self.yaw_deg)
        c, s = math.cos(psi), math.sin(psi)
        return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])

    # ------------------------------------------------------------ commands

    def apply(self, cmd: Command) -> Note | None:
        """Start executing a decoded command; returns the refusal (code ``refused``, the Tello's
        words as text, a typed cause), or None if accepted.

        Freshness, source pre-emption and decoding are the caller's business (they belong to
        the link, not the airframe). Any accepted command resets the auto-land timer.
        """
        reason = self._apply(cmd)
        if reason is None:
            self.last_cmd_s = self.t
        return reason

    def _apply(self, cmd: Command) -> Note | None:
        c = self.cfg
        if isinstance(cmd, EmergencyCmd):
            if self.phase != Phase.LANDED:
                self._interrupt(cmd.KIND)
                self.phase = Phase.FALLING
                self.task = None
                self.rc_until_s = None
                self._event("emergency", "emergency: motors stopped, falling")
            return None
        if isinstance(cmd, ReleaseCmd):
            return None
        if isinstance(cmd, TakeoffCmd):
            if self.phase != Phase.LANDED:
                return _refusal("error already flying", "already_flying")
            if self.battery_pct < c.battery_takeoff_pct:
                return _refusal(f"error battery low ({self.battery_pct:.0f} %)", "battery")
            ground = self.ground_m()
            target = min(ground + c.takeoff_m, c.max_height_m)
            self.phase = Phase.TAKING_OFF
            self.landing_cause = None
            self.collided = False
            self.task = _Task(
                "takeoff",
                np.array([self.pos[0], self.pos[1], target]),
                None,
                c.climb_speed_m_s,
                self.t + 10.0,
                cmd,
            )
            return None
        if isinstance(cmd, RcCmd):
            if not self.flying:
                # The Tello ignores sticks on the ground; a zero rc is a keep-alive, not an error.
                return None if cmd.is_zero() else _refusal("error Not flying", "not_flying")
            if self.busy:
                # Sticks take over from a running SDK move (as on the Tello's joystick mode).
                if self.phase != Phase.FLYING:
                    return _refusal(f"error busy: {self.phase.value}", "busy")
                self._interrupt(cmd.KIND)
                self.task = None
            k = c.rc.cm_s_per_unit / 100.0
            self.v_set = np.array([cmd.fb * k, -cmd.lr * k, cmd.ud * k])
            self.yaw_rate_set = cmd.yaw * c.rc.deg_s_per_unit
            assert cmd.ttl_ms is not None
            self.rc_until_s = None if cmd.is_zero() else self.t + cmd.ttl_ms / 1000.0
            return None
        if not self.flying:
            if isinstance(cmd, StopCmd):
                return None
            return _refusal("error Not flying", "not_flying")
        if isinstance(cmd, LandCmd):
            if self.phase == Phase.LANDING:
                return None
            self._interrupt(cmd.KIND)
            self._land_cmd = cmd
            self.task = None
            self.rc_until_s = None
            self.v_set[:] = 0.0
            self.yaw_rate_set = 0.0
            self.phase = Phase.LANDING
            return None
        if isinstance(cmd, StopCmd):
            if self.phase != Phase.FLYING:
                return _refusal(f"error busy: {self.phase.value}", "busy")
            self._interrupt(cmd.KIND)
            self._hover()
            return None
        if self.busy:
            label = self.task.label if self.task else self.phase.value
            return _refusal(f"error busy: {label} in progress", "busy")
        if isinstance(cmd, MoveCmd):
            return self._start_move(cmd)
        if isinstance(cmd, GoCmd):
            delta = self.body_to_world((cmd.x / 100.0, cmd.y / 100.0, cmd.z / 100.0))
            return self._start_linear(cmd.sdk(), delta, cmd.speed / 100.0, cmd)
        return _refusal(f"error unknown command {type(cmd).__name__}", "invalid")

    def _interrupt(self, by: str, cause: Cause = "superseded") -> None:
        """A running move cut short by ``by`` (stop, land, emergency, sticks, a failsafe): say so,
        naming it, so its sender stops waiting for its ``completed``."""
        t = self.task
        if t is not None and t.cmd is not None and not isinstance(t.cmd, TakeoffCmd):
            self._event("interrupted", f"{t.label} interrupted by {by}", cause, t.cmd)

    def _start_move(self, cmd: MoveCmd) -> Note | None:
        c = self.cfg
        if cmd.op in MOVE_TURN_OPS:
            assert cmd.deg is not None
            sign = 1.0 if cmd.op == "cw" else -1.0
            self.rc_until_s = None
            self.v_set[:] = 0.0
            duration = cmd.deg / c.yaw_speed_deg_s
            self.task = _Task(
                cmd.sdk(),
                None,
                self.yaw_deg + sign * cmd.deg,
                c.yaw_speed_deg_s,
                self.t + 2 * duration + 3.0,
                cmd,
            )
            return None
        assert cmd.cm is not None
        d = cmd.cm / 100.0
        body = {
            "forward": (d, 0.0, 0.0),
            "back": (-d, 0.0, 0.0),
            "left": (0.0, d, 0.0),
            "right": (0.0, -d, 0.0),
            "up": (0.0, 0.0, d),
            "down": (0.0, 0.0, -d),
        }[cmd.op]
        return self._start_linear(cmd.sdk(), self.body_to_world(body), c.move_speed_cm_s / 100.0, cmd)

    def _start_linear(self, label: str, delta: np.ndarray, speed: float, cmd: Command) -> Note | None:
        c = self.cfg
        target = self.pos + delta
        if not c.min_height_m - 1e-6 <= target[2] <= c.max_height_m + 1e-6:
            return _refusal(
                f"error out of height envelope: {label} would end at {target[2]:.2f} m, "
                f"allowed {c.min_height_m:.2f}..{c.max_height_m:.2f} m",
                "envelope",
            )
        self.rc_until_s = None
        self.yaw_rate_set = 0.0
        duration = float(np.linalg.norm(delta)) / speed
        self.task = _Task(label, target, None, speed, self.t + 2 * duration + 3.0, cmd)
        return None

    def _hover(self) -> None:
        self.task = None
        self.rc_until_s = None
        self.v_set[:] = 0.0
        self.yaw_rate_set = 0.0

    # ------------------------------------------------------------ dynamics

    def step(self, dt: float) -> None:
        """Advance the model by ``dt`` seconds (call at >= 50 Hz for faithful lags)."""
        c = self.cfg
        self.t += dt
        drain = c.drain_flying_pct_s if self.phase != Phase.LANDED else c.drain_idle_pct_s
        self.battery_pct = max(0.0, self.battery_pct - drain * dt)
        if self.phase == Phase.LANDED:
            self.vel[:] = 0.0
            self.acc[:] = 0.0
            self.yaw_rate = 0.0
            return
        if self.phase == Phase.FALLING:
            self._fall(dt)
            return
        # Safety timers: the Tello's 15 s rule and a low battery land it.
        if self.phase == Phase.FLYING:
            if self.t - self.last_cmd_s >= c.auto_land_s:
                self._interrupt("auto-land", "auto_land")
                self._hover()
                self.phase = Phase.LANDING
                self.landing_cause = "auto_land"
                self._event("land", f"auto-land: no command for {c.auto_land_s:.0f} s", "auto_land")
            elif self.battery_pct <= c.battery_land_pct:
                self._interrupt("a low battery", "battery")
                self._hover()
                self.phase = Phase.LANDING
                self.landing_cause = "battery"
                self._event("land", f"battery {self.battery_pct:.0f} %: landing", "battery")
        if self.rc_until_s is not None and self.t >= self.rc_until_s:
            self.rc_until_s = None
            self.v_set[:] = 0.0
            self.yaw_rate_set = 0.0
            self._event("hover", "rc ttl expired: hovering", "rc_ttl")
        v_world_set = self._velocity_set_point()
        a_v = 1.0 - math.exp(-dt / c.tau_vel_s)
        a_y = 1.0 - math.exp(-dt / c.tau_yaw_s)
        new_vel = self.vel + (v_world_set - self.vel) * a_v
        self.acc = (new_vel - self.vel) / dt
        self.vel = new_vel
        if self.task is None or self.task.yaw_target is None:
            # An SDK turn shapes its own rate in _turn; otherwise the rc set point, lagged.
            self.yaw_rate += (self.yaw_rate_set - self.yaw_rate) * a_y
        self._turn(dt)
        self._translate(self.vel * dt)
        self._finish_tasks()

    def _velocity_set_point(self) -> np.ndarray:
        c = self.cfg
        if self.phase == Phase.LANDING:
            return np.array([0.0, 0.0, -c.land_speed_m_s])
        t = self.task
        if t is not None and t.target is not None:
            err = t.target - self.pos
            dist = float(np.linalg.norm(err))
            if dist < 1e-9:
                return np.zeros(3)
            # Ease in: the speed set point falls off near the target (no overshoot through lag).
            speed = min(t.speed, dist / c.tau_pos_s)
            return err / dist * speed
        return self.body_to_world(self.v_set)

    def _turn(self, dt: float) -> None:
        t = self.task
        if t is not None and t.yaw_target is not None:
            err = t.yaw_target - self.yaw_deg
            # Spin up with the yaw lag, brake at a constant rate so the turn stops on target.
            want = math.copysign(min(t.speed, math.sqrt(2.0 * self.cfg.yaw_brake_deg_s2 * abs(err))), err)
            self.yaw_rate += (want - self.yaw_rate) * (1.0 - math.exp(-dt / self.cfg.tau_yaw_s))
            step = self.yaw_rate * dt
            if abs(step) >= abs(err) or step * err < 0:
                step = err if abs(err) < 0.5 else step
            self.yaw_deg += step
            if abs(t.yaw_target - self.yaw_deg) < 0.05:
                self.yaw_deg = t.yaw_target
        else:
            self.yaw_deg += self.yaw_rate * dt
        # Keep the unwrapped target consistent with the wrapped yaw.
        wrapped = wrap_deg(self.yaw_deg)
        if t is not None and t.yaw_target is not None:
            t.yaw_target += wrapped - self.yaw_deg
        self.yaw_deg = wrapped

    def _translate(self, delta: np.ndarray) -> None:
        c = self.cfg
        new = self.pos + delta
        if self.phase == Phase.LANDING:
            rest = self._rest_z(self.ground_m())
            if new[2] <= rest:
                new[2] = rest
                self.pos = new
                self._landed("landed")
                return
        elif self.phase in (Phase.FLYING, Phase.TAKING_OFF):
            # The height envelope is a hard limit of the flight controller, not a collision.
            lo = c.min_height_m if self.phase == Phase.FLYING else -math.inf
            new[2] = min(max(new[2], lo), c.max_height_m)
        self._move_checked(new)

    def _move_checked(self, new: np.ndarray) -> bool:
        """Move to ``new`` unless the swept body hits something; True on a collision."""
        frac = self.world.sweep(self.pos, new, ignore_floor=True)
        if frac is None:
            self.pos = new
            return False
        # Stop just short of the contact point, so the next motion starts outside every box.
        d = new - self.pos
        back = min(frac, max(0.0, frac - 0.005 / max(float(np.linalg.norm(d)), 1e-9)))
        self.pos = self.pos + d * back
        self.vel[:] = 0.0
        self.acc[:] = 0.0
        self.collided = True
        self.collisions += 1
        self._event(
            "collision",
            f"hit an obstacle at ({self.pos[0]:.2f}, {self.pos[1]:.2f}, {self.pos[2]:.2f}) m",
            "collision",
        )
        if self.phase == Phase.FALLING:
            self._landed("landed")
        else:
            if self.task is not None:
                t = self.task
                self._event("interrupted", f"error {t.label} aborted: collision", "collision", t.cmd)
            self._hover()
            if self.phase == Phase.TAKING_OFF:
                self.phase = Phase.FLYING
        return True

    def _fall(self, dt: float) -> None:
        self.vel[0:2] *= math.exp(-dt / 0.5)
        self.vel[2] -= GRAVITY * dt
        new = self.pos + self.vel * dt
        ground = self._rest_z(self.ground_m())
        if new[2] <= ground:
            new[2] = ground
            self.pos[2] = max(self.pos[2], ground)
            self._move_checked(new)
            if self.phase == Phase.FALLING:
                self._landed("landed")
            return
        self._move_checked(new)

    def _landed(self, why: str) -> None:
        was = self.phase
        self.phase = Phase.LANDED
        self.vel[:] = 0.0
        self.acc[:] = 0.0
        self._hover()
        reason = "emergency: fell to the ground" if was == Phase.FALLING else "landed"
        self._event("landed", reason if why == "landed" else why)
        land, self._land_cmd = self._land_cmd, None
        if land is not None and was == Phase.LANDING:
            self._event("completed", "ok land", cmd=land)

    def _finish_tasks(self) -> None:
        t = self.task
        if self.phase == Phase.TAKING_OFF and t is not None and t.target is not None:
            if abs(t.target[2] - self.pos[2]) < 0.01 or self.t > t.deadline_s:
                self.task = None
                self.phase = Phase.FLYING
                self.vel[:] = 0.0
                self.acc[:] = 0.0
                self._event("took_off", f"hovering at {self.pos[2]:.2f} m")
                if t.cmd is not None:
                    self._event("completed", "ok takeoff", cmd=t.cmd)
            return
        if t is None:
            return
        done = False
        if t.target is not None:
            done = float(np.linalg.norm(t.target - self.pos)) < 0.01
        elif t.yaw_target is not None:
            done = abs(t.yaw_target - self.yaw_deg) < 0.05
        if done or self.t > t.deadline_s:
            self.task = None
            if done and t.target is not None:
                # Snap the last centimetre so an acknowledged move is exactly as long as asked.
                self._move_checked(t.target.copy())
            self.vel[:] = 0.0
            self.acc[:] = 0.0
            self.yaw_rate = 0.0
            if done:
                self._event("completed", f"ok {t.label}", cmd=t.cmd)
            else:
                self._event("interrupted", f"error {t.label} timed out", "timeout", t.cmd)

    # ------------------------------------------------------------ teleport (the env's step mode)

    def teleport_step(self, yaw_deg: float, forward_m: float, climb_m: float) -> tuple[float, bool]:
        """Turn in place by ``yaw_deg`` (cw +), then fly straight forward/up; no dynamics.

        The body is swept along the segment; on contact it stops short and ``collided`` is set.
        Returns (horizontal distance flown in m, collided this step).
        """
        self.yaw_deg = wrap_deg(self.yaw_deg + yaw_deg)
        delta = self.body_to_world((forward_m, 0.0, climb_m))
        before = self.pos.copy()
        hit = self._move_checked(self.pos + delta)
        self.vel[:] = 0.0
        return float(math.hypot(self.pos[0] - before[0], self.pos[1] - before[1])), hit

    # ------------------------------------------------------------ telemetry

    def state_msg(self) -> State:
        """Telemetry in the shared State (not stamped: the publisher's Sequencer does that)."""
        c = self.cfg
        vb = self.world_to_body(self.vel) * 100.0
        ab = self.world_to_body(self.acc)
        pitch = float(np.clip(-ab[0] * c.tilt_per_m_s2_deg, -30, 30))
        roll = float(np.clip(-ab[1] * c.tilt_per_m_s2_deg, -30, 30))
        tof = (self.pos[2] - self.ground_m()) * 100.0
        return State(
            flying=self.flying,
            battery_pct=round(float(self.battery_pct), 1),
            height_cm=round(self.height_m() * 100.0, 1),
            yaw_deg=round(float(self.yaw_deg), 2),
            pitch_deg=round(pitch, 2),
            roll_deg=round(roll, 2),
            vel_cm_s=[round(float(v), 1) for v in vb],
            tof_cm=round(float(max(10.0, tof)), 1),
            pose_m=[round(float(v), 4) for v in self.pos],
            collided=bool(self.collided),
            landing_cause=self.landing_cause,
        )
