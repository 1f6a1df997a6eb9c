"""The 7x7 action grid (49 actions) and its mapping to Tello commands.

Action ``a`` in 0..48: row ``r = a // 7`` (0 = top, climb), column ``c = a % 7`` (0 = left).
Yaw ``psi = (c - 3) * d_psi`` (positive = turn right = Tello ``cw``), climb angle
``theta = (3 - r) * d_theta`` (positive = up), then one forward step of horizontal length ``L``
and vertical change ``L * tan(theta)``. Defaults follow PEDRA: ``d = FOV / (7 * 1.5)``. Frame:
z up, yaw in degrees clockwise seen from above (the Tello's sense).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.camera import HFOV_DEG, VFOV_DEG
from shared.messages import RC_TTL_MAX_MS, Command, GoCmd, MoveCmd, RcCmd

#: The flight envelope, in cm above the take-off floor: the grid's moves stay inside it, the
#: simulator's flight controller holds it (``sim.vehicle.VehicleConfig``), arenas lay out their
#: flight band by it, and the edge's ceiling failsafe sits ``EDGE_CEILING_MARGIN_CM`` above it
#: (the Tello's height reading wanders by about that much).
HEIGHT_MIN_CM = 30.0
HEIGHT_MAX_CM = 280.0
EDGE_CEILING_MARGIN_CM = 20.0

STRAIGHT_ACTION = 24


@dataclass(frozen=True)
class GridMove:
    """What one action asks for, in the units the Tello executes (whole degrees and cm)."""

    action: int
    row: int
    col: int
    #: Positive = clockwise (turn right), rounded to whole degrees as the SDK takes them.
    yaw_deg: int
    climb_deg: float
    #: Horizontal forward step (cm) and vertical change (cm, positive up).
    forward_cm: int
    climb_cm: int


@dataclass(frozen=True)
class RcCalibration:
    """How stick units map to speed; the simulator uses the same constants.

    Configuration, not physics: calibrate against the real drone (Tello in SDK mode flies roughly
    1 m/s at full stick with the default ``speed``).
    """

    cm_s_per_unit: float = 1.0
    deg_s_per_unit: float = 1.0


@dataclass(frozen=True)
class ActionGrid:
    steps: int = 7
    hfov_deg: float = HFOV_DEG
    vfov_deg: float = VFOV_DEG
    fov_divisor: float = 1.5
    step_m: float = 0.4
    #: Speed of each ``go`` in step mode (cm/s, Tello range 10..100).
    go_speed: int = 60

    def __post_init__(self) -> None:
        if self.steps < 1 or self.steps % 2 == 0:
            raise ValueError("the grid needs an odd number of steps so that one action flies straight")
        if round(self.step_m * 100) < 20:
            raise ValueError("step_m must be >= 0.2 m so every action is a legal Tello go")

    @property
    def n_actions(self) -> int:
        return self.steps * self.steps

    @property
    def centre(self) -> int:
        return self.steps // 2

    @property
    def straight_action(self) -> int:
        return self.centre * self.steps + self.centre

    @property
    def d_psi_deg(self) -> float:
        return self.hfov_deg / (self.steps * self.fov_divisor)

    @property
    def d_theta_deg(self) -> float:
        return self.vfov_deg / (self.steps * self.fov_divisor)

    def mirror(self, action: int) -> int:
        """The same move seen in a mirror: yaw reversed (column ``c`` -> ``steps - 1 - c``), same climb."""
        r, c = divmod(int(action), self.steps)
        return r * self.steps + (self.steps - 1 - c)

    def decode(self, action: int) -> GridMove:
        if not 0 <= int(action) < self.n_actions:
            raise ValueError(f"action {action} outside 0..{self.n_actions - 1}")
        a = int(action)
        r, c = divmod(a, self.steps)
        psi = (c - self.centre) * self.d_psi_deg
        theta = (self.centre - r) * self.d_theta_deg
        forward_cm = round(self.step_m * 100)
        climb_cm = round(forward_cm * math.tan(math.radians(theta)))
        return GridMove(a, r, c, round(psi), theta, forward_cm, climb_cm)

    def step_commands(
        self,
        action: int,
        height_cm: float | None = None,
        min_height_cm: float = HEIGHT_MIN_CM,
        max_height_cm: float = HEIGHT_MAX_CM,
    ) -> list[Command]:
        """Tello commands for ``step`` mode: an optional ``cw``/``ccw``, then ``go x 0 z``.

        The climb is clipped so the vehicle stays inside the height envelope (when its height is
        known); ``x >= 20`` keeps ``go`` legal whatever ``z`` is.
        """
        m = self.decode(action)
        cmds: list[Command] = []
        if m.yaw_deg > 0:
            cmds.append(MoveCmd(op="cw", deg=m.yaw_deg))
        elif m.yaw_deg < 0:
            cmds.append(MoveCmd(op="ccw", deg=-m.yaw_deg))
        z = m.climb_cm
        if height_cm is not None:
            z = int(max(min_height_cm - height_cm, min(max_height_cm - height_cm, z)))
        cmds.append(GoCmd(x=m.forward_cm, y=0, z=int(z), speed=self.go_speed))
        return cmds

    @staticmethod
    def turn_commands(yaw_deg: int) -> list[Command]:
        """A turn in place (no forward step; the pilot's reflex): one ``cw``/``ccw``, none for 0."""
        yaw = int(yaw_deg)
        if yaw > 0:
            return [MoveCmd(op="cw", deg=yaw)]
        if yaw < 0:
            return [MoveCmd(op="ccw", deg=-yaw)]
        return []

    @staticmethod
    def turn_rc(
        yaw_deg: float, period_s: float, calib: RcCalibration | None = None, ttl_ms: int | None = None
    ) -> RcCmd:
        """An ``rc`` with only yaw, held for ``period_s``, that turns ``yaw_deg`` in place.

        Raises ValueError, as :meth:`rc_command` does, for a turn the sticks cannot make in the period.
        """
        calib = calib or RcCalibration()
        if period_s <= 0:
            raise ValueError("period_s must be > 0")
        yaw = yaw_deg / period_s / calib.deg_s_per_unit
        if abs(yaw) > 100:
            raise ValueError(
                f"rc yaw would need {yaw:.0f} (> 100) to turn {yaw_deg} degrees in {period_s} s: "
                "turn less per period or recalibrate"
            )
        return RcCmd(lr=0, fb=0, ud=0, yaw=round(yaw), ttl_ms=_rc_ttl(period_s, ttl_ms))

    def rc_command(
        self, action: int, period_s: float, calib: RcCalibration | None = None, ttl_ms: int | None = None
    ) -> RcCmd:
        """An ``rc`` held for ``period_s`` that covers the same displacement as one step.

        Raises ValueError when the period is too short for the sticks to reach (never clamps
        into a different manoeuvre), or so long that its ttl would pass ``RC_TTL_MAX_MS``.
        """
        calib = calib or RcCalibration()
        if period_s <= 0:
            raise ValueError("period_s must be > 0")
        m = self.decode(action)
        fb = m.forward_cm / period_s / calib.cm_s_per_unit
        ud = m.climb_cm / period_s / calib.cm_s_per_unit
        yaw = m.yaw_deg / period_s / calib.deg_s_per_unit
        for name, val in (("fb", fb), ("ud", ud), ("yaw", yaw)):
            if abs(val) > 100:
                raise ValueError(
                    f"rc {name} would need {val:.0f} (> 100) to cover one step in {period_s} s: "
                    "lengthen the control period or recalibrate"
                )
        return RcCmd(lr=0, fb=round(fb), ud=round(ud), yaw=round(yaw), ttl_ms=_rc_ttl(period_s, ttl_ms))


def _rc_ttl(period_s: float, ttl_ms: int | None) -> int:
    """An ``rc``'s ttl: as given, else 1.5 x its period; refused past the wire's ``RC_TTL_MAX_MS``."""
    ttl = ttl_ms if ttl_ms is not None else max(1, round(period_s * 1000 * 1.5))
    if ttl > RC_TTL_MAX_MS:
        raise ValueError(
            f"rc ttl {ttl} ms (1.5 x the {period_s} s period) is over the wire's {RC_TTL_MAX_MS} ms "
            f"limit: use a control period of at most {RC_TTL_MAX_MS / 1500:.3f} s"
        )
    return ttl
