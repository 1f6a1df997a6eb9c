"""``MavNav-v0``: the Gymnasium env the trainer and the evaluation use (through the registry).

Observation: the policy view from the shared contract, uint8 (1, 128, 128): metric depth of a
128x96 render -> ``depth_to_view(kind="metric")`` -> ``view_to_uint8``, in the view contract of
``view_version`` (1 by default; 2 anchors the far reference at ``shared.view.FAR_REF_M``); or with
``obs="rgb"`` the render squashed to (3, 128, 128) uint8. Action: ``Discrete(49)``, the shared
7x7 grid. Reward: ``shared.reward.reward_metric`` on the ground-truth metric depth of the frame
after the action (never the noised observation). ``terminated`` on collision; ``truncated`` at
``max_steps`` or when the flown distance reaches ``cap_m``.

Motion modes: ``step`` turns in place by the grid's yaw, then teleports one ``step_m`` step (0.4 m
by default; climb clipped to the height envelope) with the body swept along the segment; ``rc``
holds the grid's ``rc`` command for ``rc_period_s`` and integrates the vehicle model with its lags.

Domain randomisation is one :class:`Randomisation` (a dataclass, a dict of its fields, a preset
name ``"none"``/``"train"``, or a JSON file path), all drawn from ``self.np_random``.

``info`` keys: ``step_m``, ``distance_m``, ``safe_flight_m``, ``progress`` (``max_reach_m``,
``area_m2``), ``pose`` (x, y, z m, yaw deg cw), ``free_centre`` (view pixels or None),
``collided``, ``steps``, ``arena``.
Extra public methods (reach them via ``env.unwrapped``): :meth:`policy_settings` (what a policy's
contract is built from), :meth:`render_rgbd`, :meth:`arena_map`, :meth:`start_pose`, and the
attribute ``account`` (the flight's ``FlightAccount``, path included).
"""

from __future__ import annotations

import functools
import json
import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.grid import ActionGrid, GridMove, RcCalibration
from shared.messages import RcCmd
from shared.msf import FlightAccount
from shared.policy_settings import PolicySettings
from shared.reward import DEFAULT_FREE_M, reward_metric
from shared.view import (
    METRIC_SPAN_MIN,
    VIEW_SIZE,
    ViewContract,
    contract_for_version,
    depth_to_view,
    metres_from_inverse,
    resize_to_view,
    to_inverse,
    view_to_uint8,
)
from sim.arenas import ArenaMap, ArenaSpec, MetaConfig, Pose, StartSampler, arena_map, build_arena
from sim.vehicle import Vehicle, VehicleConfig
from sim.world import Lighting, World

ObsKind = Literal["depth", "rgb"]
Mode = Literal["step", "rc"]


@dataclass(frozen=True)
class EstimatorError:
    """A model of a depth estimator's error, applied to inverse depth ``t`` before the view.

    Per frame: ``p = scale * (G(t) ** gamma + shift * median + n * noise_std * span)``, clipped at
    0, where ``G`` is a Gaussian blur of ``blur_px``, ``log gamma ~ N(gamma_mean, gamma_std)``,
    ``log scale ~ N(0, scale_std)``, ``shift ~ N(0, shift_std)``, ``median`` and ``span``
    (p98 - p2) are those of ``G(t) ** gamma``, and ``n`` is a unit-variance Gaussian field whose
    autocorrelation falls to 1/e at ``noise_corr_px`` (white per pixel when 0).

    The view normalises each frame by its percentiles, so a pure per-frame scale and shift of
    inverse depth changes the view only through clipping and the minimum span; ``gamma`` (inverse
    depth raised to a random power) and the residual noise are what normalisation cannot undo:
    ``noise_std`` is therefore in units of the view's 0..1 range. The depth work fits these numbers
    from the student's real errors (``gcs/depth/error_model.py``) and saves them as JSON.

    ``output`` says what the imitated estimator gives. ``"inverse"`` (relative depth): ``p`` is
    made into the view as relative inverse depth, so it fits only view version 1. ``"metric"``
    (a metric student): ``p`` is inverse depth in 1/m, its scale means something, and the view is
    made from ``1 / p`` metres in the env's own view contract (any version); ``scale_mean`` and
    ``shift_mean`` then carry the estimator's systematic bias (``log scale ~ N(scale_mean,
    scale_std)``, ``shift ~ N(shift_mean, shift_std)``).
    """

    #: Gaussian blur sigma (pixels of the render).
    blur_px: float = 0.0
    #: Std of the log of a per-frame scale on inverse depth.
    scale_std: float = 0.0
    #: Std of a per-frame shift on inverse depth, in units of the frame's median (after blur and
    #: gamma); applied before the scale: ``scale * (G(t) ** gamma + shift * median)``.
    shift_std: float = 0.0
    #: Std of a per-frame exponent's log around ``gamma_mean`` (non-linear distortion).
    gamma_std: float = 0.0
    #: Mean of the exponent's log (the student's is +0.2: it compresses the far range).
    gamma_mean: float = 0.0
    #: Std of the residual per-pixel noise, in units of the frame's p2-p98 span (the view's range).
    noise_std: float = 0.0
    #: Distance (render pixels) where the noise's autocorrelation falls to 1/e; 0 = white noise.
    noise_corr_px: float = 0.0
    #: Share of each draw's variance (log scale, shift, log gamma, the noise field) that persists
    #: from frame to frame within an episode (:class:`SlowDraws`); 0 = every frame drawn afresh.
    temporal_frac: float = 0.0
    #: Frame-to-frame correlation of that persisting part: ``corr(lag k) = temporal_frac * rho**k``.
    temporal_rho: float = 0.0
    #: What the imitated estimator outputs: ``"inverse"`` (relative) or ``"metric"`` (1/m).
    output: str = "inverse"
    #: Mean of the log scale (a metric estimator's scale bias; 0 = unbiased).
    scale_mean: float = 0.0
    #: Mean of the shift, in units of the frame's median (a metric estimator's offset).
    shift_mean: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.temporal_frac <= 1.0 and 0.0 <= self.temporal_rho < 1.0):
            raise ValueError(
                f"estimator temporal_frac must be in [0, 1] and temporal_rho in [0, 1), got "
                f"{self.temporal_frac}, {self.temporal_rho}"
            )
        if self.output not in ("inverse", "metric"):
            raise ValueError(f"estimator output must be 'inverse' or 'metric', got {self.output!r}")

    @property
    def active(self) -> bool:
        means = (self.gamma_mean, self.scale_mean, self.shift_mean)
        stds = (self.blur_px, self.scale_std, self.shift_std, self.gamma_std, self.noise_std)
        return any(v != 0 for v in means) or any(v > 0 for v in stds)


#: Autocorrelation of bilinearly interpolated white noise (cell ``L``) falls to 1/e at ``0.86 L``
#: (1 - 1.5 x**2 + 0.75 x**3 = 1/e, x = lag / L): the cell for a wanted correlation length.
_CELL_PER_CORR = 1.0 / 0.86


@functools.lru_cache(maxsize=16)
def _noise_grid(h: int, w: int, corr_px: float) -> tuple[tuple[int, int], tuple[int, int], np.ndarray]:
    """For ``corr_px`` at h x w: the coarse grid's size, the upsampled size (the grid's nodes one
    cell apart, a margin all round, so no border half-cell is flat) and the per-pixel factor of
    the central h x w crop that makes it unit-variance (interpolation shrinks it between nodes)."""
    if corr_px <= 0:
        return (h, w), (h, w), np.ones((h, w), np.float32)
    cell = max(corr_px * _CELL_PER_CORR, 1.0)
    gh, gw = math.ceil(h / cell) + 2, math.ceil(w / cell) + 2
    uh, uw = round(gh * cell), round(gw * cell)
    # The upsampling is linear: out = Ry @ z @ Rx.T, so the variance at (i, j) of unit white z is
    # sum_k Ry[i, k]**2 * sum_l Rx[j, l]**2; resizing identities gives Ry and Rx exactly.
    oy, ox = (uh - h) // 2, (uw - w) // 2
    ry = cv2.resize(np.eye(gh, dtype=np.float32), (gh, uh), interpolation=cv2.INTER_LINEAR)[oy : oy + h]
    rx = cv2.resize(np.eye(gw, dtype=np.float32), (gw, uw), interpolation=cv2.INTER_LINEAR)[ox : ox + w]
    var = np.outer((ry**2).sum(1), (rx**2).sum(1))
    return (gh, gw), (uh, uw), (1.0 / np.sqrt(var)).astype(np.float32)


class SlowDraws:
    """Unit-variance Gaussian draws of which a share ``frac`` of the variance persists in time.

    ``x_t = sqrt(frac) * s_t + sqrt(1 - frac) * e_t`` with fresh ``e_t`` every frame and a slow
    part ``s_t = rho * s_(t-1) + sqrt(1 - rho**2) * eta_t`` (``s_0 ~ N(0, 1)`` after each
    :meth:`reset`, at the start of an episode), so ``corr(x_t, x_(t+k)) = frac * rho**k``. The
    student's view error correlates 0.32 / 0.30 / 0.27 / 0.23 at lags 1 / 2 / 5 / 10 in the
    hallway (docs/results.md): a third of it persists, decaying slowly, the rest is new each frame.
    With ``frac = 0`` it is plain ``rng.standard_normal``.
    """

    def __init__(self, frac: float = 0.0, rho: float = 0.0) -> None:
        self.frac = float(frac)
        self.rho = float(rho)
        self._slow: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        self._slow.clear()

    def normal(self, rng: np.random.Generator, name: str, shape: tuple[int, ...] = ()) -> np.ndarray:
        """Draws of ``shape`` (float32) for the quantity ``name`` (each has its own slow part)."""
        fresh = rng.standard_normal(shape, dtype=np.float32)
        if self.frac <= 0:
            return fresh
        prev = self._slow.get(name)
        if prev is None or prev.shape != shape:
            slow = rng.standard_normal(shape, dtype=np.float32)
        else:
            eta = rng.standard_normal(shape, dtype=np.float32)
            slow = np.float32(self.rho) * prev + np.float32(math.sqrt(1.0 - self.rho**2)) * eta
        self._slow[name] = slow
        return np.float32(math.sqrt(self.frac)) * slow + np.float32(math.sqrt(1.0 - self.frac)) * fresh


def correlated_noise(
    rng: np.random.Generator,
    h: int,
    w: int,
    corr_px: float,
    draws: Callable[[tuple[int, ...]], np.ndarray] | None = None,
) -> np.ndarray:
    """A unit-variance Gaussian field (h, w) float32 with autocorrelation 1/e at ``corr_px``.

    Cheap: white noise on a coarse grid, bilinear upsampling with cv2.resize, a fixed per-pixel
    normalisation (some microseconds at 128x96, against a millisecond for the render). ``draws``
    makes the coarse grid's unit normals instead of ``rng`` (:class:`SlowDraws`: in time too).
    """
    (gh, gw), (uh, uw), norm = _noise_grid(int(h), int(w), float(corr_px))
    z = rng.standard_normal((gh, gw), dtype=np.float32) if draws is None else draws((gh, gw))
    if (gh, gw) == (h, w):
        return z
    up = cv2.resize(z, (uw, uh), interpolation=cv2.INTER_LINEAR)
    oy, ox = (uh - h) // 2, (uw - w) // 2
    return up[oy : oy + h, ox : ox + w] * norm


@dataclass(frozen=True)
class Randomisation:
    """Domain randomisation settings (0 / False = off). All noise comes from ``env.np_random``."""

    #: Camera pitch offset drawn per episode (deg, std).
    camera_pitch_std_deg: float = 0.0
    #: Per-frame camera jitter in yaw, pitch and roll (deg, std).
    camera_jitter_deg: float = 0.0
    #: Actions take effect this many steps late (the first ones repeat the straight action).
    action_latency_steps: int = 0
    #: Noise on the executed yaw and climb angles (deg, std), as PEDRA's teleport had.
    angle_noise_deg: float = 0.0
    #: Multiplicative Gaussian noise on metric depth (std, e.g. 0.02 = 2 %).
    depth_noise_std: float = 0.0
    #: Fraction of pixels dropped (set to "no return", which the view shows as far).
    pixel_dropout: float = 0.0
    estimator: EstimatorError = field(default_factory=EstimatorError)
    #: New tints and materials per episode.
    appearance: bool = False
    #: New light direction, colour and shading per episode.
    lighting: bool = False

    @classmethod
    def preset(cls, name: str) -> Randomisation:
        if name == "none":
            return cls()
        if name == "train":
            return cls(
                camera_pitch_std_deg=2.0,
                camera_jitter_deg=0.5,
                angle_noise_deg=1.0,
                depth_noise_std=0.02,
                pixel_dropout=0.005,
                estimator=EstimatorError(blur_px=0.7, scale_std=0.1, shift_std=0.05, gamma_std=0.1),
                appearance=True,
                lighting=True,
            )
        raise ValueError(f"unknown randomisation preset {name!r} (none, train) and no such file")

    @classmethod
    def coerce(cls, value: Randomisation | dict[str, Any] | str | None) -> Randomisation:
        """Accept the dataclass, a dict of its fields, a preset name or a JSON file path."""
        if value is None:
            return cls()
        if isinstance(value, Randomisation):
            return value
        if isinstance(value, str):
            path = Path(value)
            if path.suffix == ".json" and path.is_file():
                return cls.coerce(json.loads(path.read_text()))
            return cls.preset(value)
        d = dict(value)
        # "base" starts from a preset (or file) and the other keys override it, so a config can say
        # "the train preset, but with the student's fitted estimator error" without copying numbers.
        base = cls.coerce(d.pop("base")) if "base" in d else cls()
        est = d.pop("estimator", None)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown randomisation settings {sorted(unknown)}")
        out = replace(base, **d)
        if isinstance(est, dict) and "base" in est:
            # {"base": "<error_model.json>", "temporal_frac": ...}: a fitted model with a few
            # settings changed, again without copying its numbers.
            est = dict(est)
            fitted = cls._estimator_file(est.pop("base"))
            try:
                est = replace(fitted, **est)
            except TypeError as e:
                raise ValueError(f"unknown estimator settings in {sorted(est)}: {e}") from None
        if isinstance(est, str):
            est = cls._estimator_file(est)
        if est is not None:
            out = replace(out, estimator=est if isinstance(est, EstimatorError) else EstimatorError(**est))
        return out

    @classmethod
    def _estimator_file(cls, path: str) -> EstimatorError:
        """The estimator of a randomisation file such as gcs depth-train's error_model.json."""
        if not Path(path).is_file():
            raise ValueError(f"randomisation estimator file {path} not found")
        est = cls.coerce(path).estimator
        if not est.active:
            raise ValueError(f"randomisation file {path} has no estimator (an error model is expected)")
        return est

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class MavNavEnv(gym.Env[np.ndarray, np.int64]):
    """Collision-free indoor flight from a monocular view (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}  # noqa: RUF012 - gymnasium's API

    def __init__(
        self,
        arena: str | ArenaSpec = "meta",
        density: str = "medium",
        seed: int = 0,
        obs: ObsKind = "depth",
        mode: Mode = "step",
        render_size: tuple[int, int] = (128, 96),
        max_steps: int = 1000,
        cap_m: float | None = None,
        randomisation: Randomisation | dict[str, Any] | str | None = None,
        layout_every: int = 1,
        rc_period_s: float = 0.5,
        rc_substep_s: float = 0.05,
        step_m: float = 0.4,
        free_m: float = DEFAULT_FREE_M,
        start_clearance_m: float = 0.7,
        render_mode: str | None = None,
        vehicle: VehicleConfig | None = None,
        meta: MetaConfig | dict[str, Any] | None = None,
        view_version: int = 1,
    ) -> None:
        if obs not in ("depth", "rgb"):
            raise ValueError(f"obs must be 'depth' or 'rgb', got {obs!r}")
        if mode not in ("step", "rc"):
            raise ValueError(f"mode must be 'step' or 'rc', got {mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.arena = arena if isinstance(arena, str) else arena.name
        # The procedural generator's settings (arena ``meta`` only): e.g. {"corridor_p": 0.4}.
        self.meta_cfg = meta if isinstance(meta, MetaConfig) else MetaConfig.from_dict(meta or {})
        self.density = density
        self.layout_seed = int(seed)
        self.obs_kind: ObsKind = obs
        self.mode: Mode = mode
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.max_steps = int(max_steps)
        self.cap_m = cap_m
        self.rand = Randomisation.coerce(randomisation)
        # The depth view's contract (shared.view): version 2 needs metric depth, and the estimator
        # error model must then imitate a metric one (output "metric").
        self.view_contract: ViewContract = contract_for_version(int(view_version))
        est = self.rand.estimator
        self._slow_draws = SlowDraws(est.temporal_frac, est.temporal_rho)
        if self.view_contract.needs_metric and est.active and est.output != "metric":
            raise ValueError(
                f"view_version {view_version} needs metric depth; the randomisation's estimator "
                "error model imitates relative depth (use view_version 1 with it, or a model with "
                'output "metric", e.g. models/student/metric_error_model.json)'
            )
        self.layout_every = int(layout_every)
        self.rc_period_s = float(rc_period_s)
        self.rc_substep_s = float(rc_substep_s)
        self.free_m = float(free_m)
        self.render_mode = render_mode
        self.grid = ActionGrid(step_m=step_m)
        self._moves: list[GridMove] = [self.grid.decode(a) for a in range(self.grid.n_actions)]
        # Battery and the 15 s rule are the node's business; an env episode must not end on them.
        vcfg = vehicle or VehicleConfig()
        self.vcfg = replace(vcfg, drain_flying_pct_s=0.0, drain_idle_pct_s=0.0, auto_land_s=math.inf)
        self._rc_cmds = []
        if mode == "rc":
            calib: RcCalibration = self.vcfg.rc
            self._rc_cmds = [
                self.grid.rc_command(a, rc_period_s, calib, ttl_ms=round(rc_period_s * 1000 * 1.5))
                for a in range(self.grid.n_actions)
            ]
        self.action_space = spaces.Discrete(self.grid.n_actions)
        channels = 1 if obs == "depth" else 3
        self.observation_space = spaces.Box(0, 255, (channels, VIEW_SIZE, VIEW_SIZE), dtype=np.uint8)

        self.spec_arena: ArenaSpec = self._load_arena(arena, density, self.layout_seed, self.meta_cfg)
        self.world = World(self.spec_arena)
        self.vehicle = Vehicle(self.world, self.vcfg)
        self._sampler = StartSampler(self.spec_arena, clearance_m=start_clearance_m, height_m=1.0)
        self._clearance = start_clearance_m
        self._resets = 0
        self._seeded = False
        self._steps = 0
        self._pending: deque[int] = deque()
        self._pitch_offset = 0.0
        self._last_depth = np.zeros((self.render_size[1], self.render_size[0]), np.float32)
        self.account = FlightAccount(cap_m=cap_m)

    # ------------------------------------------------------------ gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and not self._seeded:
            # An env made with seed=k and reset without a seed is still reproducible.
            seed = self.layout_seed
        super().reset(seed=seed)
        self._seeded = True
        options = options or {}
        rng = self.np_random
        if self.arena == "meta":
            new_layout = "layout_seed" in options or (
                self.layout_every > 0 and self._resets % self.layout_every == 0
            )
            if new_layout:
                ls = int(options.get("layout_seed", rng.integers(0, 2**31 - 1)))
                self._rebuild(ls)
        self._resets += 1
        self._slow_draws.reset()  # the estimator error's persisting part is new each episode
        if self.rand.appearance or self.rand.lighting:
            self.world.randomise_appearance(rng, colours=self.rand.appearance, lighting=self.rand.lighting)
        if "pose" in options:
            x, y, z, yaw = options["pose"]
            pose = Pose(float(x), float(y), float(z), float(yaw))
        elif "start_index" in options:
            pose = self.start_pose(int(options["start_index"]))
        else:
            pose = self._sampler.sample(rng)
        self.vehicle.reset((pose.x, pose.y, pose.z), pose.yaw_deg, flying=True)
        self.account = FlightAccount(cap_m=self.cap_m)
        self.account.add(pose.x, pose.y, pose.z)
        self._steps = 0
        self._pending = deque([self.grid.straight_action] * self.rand.action_latency_steps)
        self._pitch_offset = (
            float(rng.normal(0.0, self.rand.camera_pitch_std_deg))
            if self.rand.camera_pitch_std_deg > 0
            else 0.0
        )
        obs, depth = self._observe()
        self._last_depth = depth
        _, free = reward_metric(depth, False, self.free_m)
        return obs, self._info(0.0, False, free.centre)

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = int(action)
        if not 0 <= a < self.grid.n_actions:
            raise ValueError(f"action {action} outside 0..{self.grid.n_actions - 1}")
        if self.rand.action_latency_steps > 0:
            self._pending.append(a)
            a = self._pending.popleft()
        v = self.vehicle
        if self.mode == "step":
            m = self._moves[a]
            yaw, climb_deg = float(m.yaw_deg), float(m.climb_deg)
            if self.rand.angle_noise_deg > 0:
                yaw += float(self.np_random.normal(0.0, self.rand.angle_noise_deg))
                climb_deg += float(self.np_random.normal(0.0, self.rand.angle_noise_deg))
            fwd = m.forward_cm / 100.0
            climb = fwd * math.tan(math.radians(climb_deg)) if climb_deg else 0.0
            z = float(v.pos[2])
            climb = min(max(climb, self.vcfg.min_height_m - z), self.vcfg.max_height_m - z)
            _, hit = v.teleport_step(yaw, fwd, climb)
        else:
            hit = self._hold_rc(self._rc_cmds[a])
        return self._after_move(hit)

    def turn(self, yaw_deg: float) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Turn in place by ``yaw_deg`` (positive = clockwise) and observe: the pilot's reflex move.

        Not one of the 49 actions (no policy is trained on it): step mode turns exactly, as a Tello
        ``cw``/``ccw``; rc mode holds a yaw-only ``rc`` for one control period, with the dynamics
        (the vehicle may drift). It takes one step of the episode's time limit, and returns what
        :meth:`step` returns.
        """
        v = self.vehicle
        if self.mode == "step":
            _, hit = v.teleport_step(float(yaw_deg), 0.0, 0.0)
        else:
            rc = self.grid.turn_rc(
                float(yaw_deg), self.rc_period_s, self.vcfg.rc, ttl_ms=round(self.rc_period_s * 1000 * 1.5)
            )
            hit = self._hold_rc(rc)
        return self._after_move(hit)

    def _hold_rc(self, cmd: RcCmd) -> bool:
        """Hold an rc command for one control period; whether the vehicle collided in it."""
        v = self.vehicle
        before = v.collisions
        v.apply(cmd)
        n = max(1, round(self.rc_period_s / self.rc_substep_s))
        for _ in range(n):
            v.step(self.rc_period_s / n)
            if v.collisions != before:
                break
        v.pop_events()
        return bool(v.collisions != before)

    def _after_move(self, hit: bool) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        v = self.vehicle
        self._steps += 1
        step_m = self.account.add(float(v.pos[0]), float(v.pos[1]), float(v.pos[2]))
        if hit:
            self.account.collide()
        obs, depth = self._observe()
        self._last_depth = depth
        reward, free = reward_metric(depth, hit, self.free_m)
        terminated = bool(hit)
        truncated = (not terminated) and (self._steps >= self.max_steps or self.account.capped)
        return obs, float(reward), terminated, bool(truncated), self._info(step_m, hit, free.centre)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        rgb, _ = self.render_rgbd(320, 240)
        return rgb

    def close(self) -> None:
        self.world.close()

    # ------------------------------------------------------------ public extras

    def policy_settings(self) -> PolicySettings:
        """What this instance's observation and actions mean: a policy's contract is built from it."""
        return PolicySettings(
            obs=self.obs_kind,
            grid=self.grid,
            motion=self.mode,
            rc_period_s=self.rc_period_s if self.mode == "rc" else None,
            rc_calibration=self.vcfg.rc,
            view=self.view_contract,
        )

    def render_rgbd(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and metric z-depth float32 (H, W, m) at the current pose (copies)."""
        v = self.vehicle
        rgb, depth = self.world.render_rgbd(
            tuple(v.pos), v.yaw_deg, int(width), int(height), pitch_deg=self._pitch_offset
        )
        return np.ascontiguousarray(rgb), depth.copy()

    def depth_m(self) -> np.ndarray:
        """The clean metric depth (H, W, m) of the last observation's frame (a copy; no new render)."""
        return self._last_depth.copy()

    def arena_map(self, cell_m: float = 0.1) -> ArenaMap:
        """Top-down occupancy of the flight band and its extent (m) for plots."""
        return arena_map(self.spec_arena, cell_m)

    def start_pose(self, index: int) -> Pose:
        """The ``index``-th fixed, seeded start pose of the current arena layout."""
        return self._sampler.fixed(index, seed=self.layout_seed)

    @property
    def pose(self) -> tuple[float, float, float, float]:
        v = self.vehicle
        return (float(v.pos[0]), float(v.pos[1]), float(v.pos[2]), float(v.yaw_deg))

    # ------------------------------------------------------------ internals

    @staticmethod
    def _load_arena(arena: str | ArenaSpec, density: str, seed: int, meta: MetaConfig) -> ArenaSpec:
        """A named arena, a spec, or a JSON file written by ``ArenaSpec.to_json``."""
        if isinstance(arena, ArenaSpec):
            return arena
        if arena.endswith(".json"):
            return ArenaSpec.from_json(Path(arena).read_text())
        return build_arena(arena, density, seed, meta)

    def _rebuild(self, layout_seed: int) -> None:
        self.layout_seed = layout_seed
        self.spec_arena = build_arena(self.arena, self.density, layout_seed, self.meta_cfg)
        self.world.build(self.spec_arena)
        self.world.lighting = Lighting()
        self._sampler = StartSampler(self.spec_arena, clearance_m=self._clearance, height_m=1.0)

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        """The observation and the clean metric depth of the current frame."""
        v = self.vehicle
        r = self.rand
        rng = self.np_random
        yaw, pitch, roll = v.yaw_deg, self._pitch_offset, 0.0
        if r.camera_jitter_deg > 0:
            j = rng.normal(0.0, r.camera_jitter_deg, 3)
            yaw, pitch, roll = yaw + float(j[0]), pitch + float(j[1]), float(j[2])
        w, h = self.render_size
        rgb, depth = self.world.render_rgbd(
            tuple(v.pos), yaw, w, h, pitch, roll, need_rgb=self.obs_kind == "rgb"
        )
        if self.obs_kind == "rgb":
            img = resize_to_view(rgb)
            obs = np.ascontiguousarray(img.transpose(2, 0, 1))
            return obs, depth
        return view_to_uint8(self._depth_view(depth))[None], depth

    def _depth_view(self, depth: np.ndarray) -> np.ndarray:
        r = self.rand
        rng = self.np_random
        d = depth
        if r.depth_noise_std > 0:
            d = d * (1.0 + rng.normal(0.0, r.depth_noise_std, d.shape).astype(np.float32))
        if r.pixel_dropout > 0:
            d = np.where(rng.random(d.shape) < r.pixel_dropout, np.float32(0.0), d)
        e = r.estimator
        if not e.active:
            return depth_to_view(d, kind="metric", span_min=METRIC_SPAN_MIN, contract=self.view_contract)
        inv = to_inverse(d, "metric")
        if e.blur_px > 0:
            inv = cv2.GaussianBlur(inv, (0, 0), e.blur_px)
        slow = self._slow_draws
        if (slow.frac, slow.rho) != (e.temporal_frac, e.temporal_rho):
            slow = self._slow_draws = SlowDraws(e.temporal_frac, e.temporal_rho)

        def unit(name: str) -> float:
            # Without a temporal part, rng.normal(0, 1) as before temporal draws existed (float64:
            # the same stream, where SlowDraws' float32 draws would not be).
            return float(slow.normal(rng, name)) if slow.frac > 0 else float(rng.normal(0.0, 1.0))

        if e.gamma_std > 0 or e.gamma_mean != 0:
            # exp(gamma_mean + N(0, std)): with gamma_mean 0 the same draw and value as before.
            log_g = e.gamma_mean + (e.gamma_std * unit("gamma") if e.gamma_std > 0 else 0.0)
            inv = np.power(np.maximum(inv, 0.0), float(np.exp(log_g)))
        if e.noise_std > 0:
            # One pass for the median and the p2-p98 span the noise is measured in (the fit's
            # units, the view's own normalisation).
            lo, med, hi = (float(x) for x in np.percentile(inv, [2.0, 50.0, 98.0]))
        else:
            med = float(np.median(inv))
        # With scale_mean and shift_mean 0 (every relative model) the same draws and values as
        # before the means existed (exp(0) is 1.0 exactly).
        log_scale = e.scale_mean + (e.scale_std * unit("scale") if e.scale_std > 0 else 0.0)
        scale = float(np.exp(log_scale))
        shift = (e.shift_mean + (e.shift_std * unit("shift") if e.shift_std > 0 else 0.0)) * med
        if e.noise_std > 0:
            # Drawn last, so settings without noise keep their exact random stream.
            h, w = inv.shape
            amp = np.float32(e.noise_std * (hi - lo))
            field_draws = (lambda shape: slow.normal(rng, "noise", shape)) if slow.frac > 0 else None
            inv = inv + amp * correlated_noise(rng, h, w, e.noise_corr_px, field_draws)
        # p = scale * (G(t) ** gamma + shift * median + noise): the fit in gcs/depth/error_model.py
        # reads shift as (b / a) / median for p ~ a * G(t) ** gamma + b.
        inv = np.maximum((inv + shift) * scale, 0.0).astype(np.float32)
        if e.output == "metric":
            # The estimate in 1/m, made into metres and the view as a metric student's is.
            est = metres_from_inverse(inv)
            return depth_to_view(est, kind="metric", span_min=METRIC_SPAN_MIN, contract=self.view_contract)
        return depth_to_view(inv, kind="inverse", span_min=METRIC_SPAN_MIN * scale)

    def _info(self, step_m: float, collided: bool, centre: tuple[float, float] | None) -> dict[str, Any]:
        acc = self.account
        return {
            "step_m": float(step_m),
            "distance_m": float(acc.distance_m),
            "safe_flight_m": float(acc.safe_flight_m),
            "progress": {"max_reach_m": float(acc.max_reach_m), "area_m2": float(acc.area_m2)},
            "pose": self.pose,
            "free_centre": centre,
            "collided": bool(collided),
            "steps": self._steps,
            "arena": self.spec_arena.name,
        }
