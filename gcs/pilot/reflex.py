"""A reflex between the policy and the vehicle: never fly into what the depth shows, turn when boxed in.

Every move of the 7x7 grid flies one step forward (0.4 m) after a turn of at most 20 degrees, so a
policy within a step of a wall across its view has no move left (session 12's crash clearance:
the median crash had 0.37 m in its best move's direction). The reflex reads the *metric* depth of
the frame the policy decided on (the metric student's estimate, or the simulator's depth) and
computes each move's *clearance*: a low percentile of the depth in the image window around the
move's direction (its yaw and climb, +- ``window_deg``). Then:

- the policy's move is clear (clearance >= ``guard_m``): it is flown (``pass``);
- another move is clear: the policy's most likely clear move is flown instead (``veto``);
- no move is clear: the vehicle turns in place by ``turn_deg`` toward the side that reads
  clearer (``turn``), and the next frame is decided again; the side is kept until a move is clear,
  so it never dithers; after ``max_turns`` turns (a full circle) it flies the clearest move
  (``forced``) rather than spin for ever.

With ``memory_frames`` the reflex also remembers: it keeps the near points of the last few
decision frames, moves them by the steps flown since (dead reckoning of the grid's moves and turns
in place, reported by :meth:`Reflex.flown`), and a remembered point now *outside* the view that
lies within ``memory_radius_m`` of a move's line blocks that move too: what the body would hit
beside it was ahead of it, in view, a step or two before. Any decision not reported flown, and any
:meth:`Reflex.forget` (a hold, an operator's take-over), clears the memory, so it only ever holds a
chain of steps the reflex itself saw flown; rc mode never reports one, so there it reads each
frame alone.

A turn in place is a plain Tello ``cw``/``ccw`` in step mode, and an ``rc`` with only yaw in rc
mode (``shared.grid.ActionGrid.turn_commands`` / ``turn_rc``); the simulator env does the same
(``MavNavEnv.turn``), so ``gcs eval --reflex`` measures what ``gcs fly --reflex`` flies.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from shared.camera import HFOV_DEG, VFOV_DEG
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args, flag_of
from shared.grid import ActionGrid

ReflexKind = Literal["pass", "veto", "turn", "forced"]


#: The prefix of the reflex's flags and ``argparse`` attributes (field ``guard_m``: ``--reflex-guard-m``).
PREFIX = "reflex_"


class ReflexSettingError(ValueError):
    """A bad :class:`ReflexConfig` setting; ``name`` is its field (a command line names its flag)."""

    def __init__(self, name: str, value: Any, why: str) -> None:
        super().__init__(f"{name} {value}: {why}")
        self.name, self.value, self.why = name, value, why


@dataclass(frozen=True)
class ReflexConfig:
    """The reflex's settings: its flags (``--reflex-guard-m`` ..., :func:`add_reflex_args`) in
    ``gcs fly``, ``gcs eval`` and ``gcs eval-sitl``."""

    #: A move whose clearance is under this (m) is blocked (1.25: chosen on tuning layouts over 1.0
    #: and 1.5, and passed on validation, by docs/results/reflex2/SELECTION.md).
    guard_m: float = field(default=1.25, metadata={"metavar": "M"})
    #: One turn in place (whole degrees, as the Tello's cw/ccw take them).
    turn_deg: int = 20
    #: Turns in a row before the clearest move is flown anyway (18 x 20 = a full circle).
    max_turns: int = 18
    #: Half width of a move's window, in degrees either side of its direction.
    window_deg: float = 11.0
    #: The percentile of the window's depth that is its clearance (5: a few near pixels count).
    percentile: float = 5.0
    #: Also the body's swept corridor: what lies ahead within this distance (m) of a move's line
    #: counts at its distance along the move, so a near obstacle beside the path, narrower than
    #: the window there, blocks it (0: the window alone).
    body_radius_m: float = field(default=0.0, metadata={"metavar": "M"})
    #: After a turn in place, a move must clear this (m) to end the turns.
    exit_guard_m: float | None = field(default=None, metadata={"metavar": "M", "help_default": "the guard"})
    #: Also remember the near points of this many earlier decision frames, moved by the steps flown
    #: since (step mode): a remembered point beside the body, out of view now, blocks a move (0: off;
    #: 4: chosen on tuning layouts over 2, and passed on validation, by
    #: docs/results/reflex2/SELECTION-memory.md).
    memory_frames: int = 4
    #: A remembered point within this distance (m) of a move's line blocks it.
    memory_radius_m: float = field(default=0.2, metadata={"metavar": "M"})

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ReflexSettingError(name, getattr(self, name), why)

        if not self.guard_m > 0:
            bad("guard_m", "the guard must be > 0 m")
        if not 1 <= self.turn_deg <= 360:
            bad("turn_deg", "a turn must be 1..360 degrees (a Tello cw/ccw)")
        if self.max_turns < 1:
            bad("max_turns", "must be >= 1")
        if not 0 < self.window_deg < 90:
            bad("window_deg", "must be in (0, 90) degrees")
        if not 0 <= self.percentile <= 100:
            bad("percentile", "must be 0..100")
        if not 0 <= self.body_radius_m < 5:
            bad("body_radius_m", "must be 0 (off) or a radius under 5 m")
        if self.exit_guard_m is not None and not self.exit_guard_m >= self.guard_m:
            bad("exit_guard_m", f"must be at least the guard ({self.guard_m} m)")
        if not 0 <= self.memory_frames <= 16:
            bad("memory_frames", "must be 0 (off) .. 16 frames")
        if not 0 < self.memory_radius_m < 5:
            bad("memory_radius_m", "must be a radius in (0, 5) m")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReflexConfig:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown reflex setting(s) {unknown}; known: {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ReflexConfig:
        """The settings of :func:`add_reflex_args`' flags; a bad one is refused (ValueError)
        naming its flag."""
        try:
            return dataclass_from_args(cls, args, prefix=PREFIX)
        except ReflexSettingError as e:
            raise ValueError(f"{flag_of(e.name, PREFIX)} {e.value}: {e.why}") from None

    def to_flags(self) -> list[str]:
        """The flags that give these settings to another command (``gcs eval-sitl`` -> ``gcs fly``)."""
        out: list[str] = []
        for name, value in dataclasses.asdict(self).items():
            if value is not None:
                out += [flag_of(name, PREFIX), str(value)]
        return out


def add_reflex_args(parser: argparse.ArgumentParser) -> None:
    """The :class:`ReflexConfig` flags, in a group ``reflex`` of ``parser``."""
    add_dataclass_args(parser.add_argument_group("reflex"), ReflexConfig, prefix=PREFIX)


@dataclass(frozen=True)
class Reflexed:
    """What the reflex made of one decision."""

    kind: ReflexKind
    #: The move to fly (the policy's for ``pass``); for ``turn``, the policy's (not flown).
    action: int
    #: Signed turn in place (positive = clockwise, Tello ``cw``) for ``turn``; else 0.
    turn_deg: int
    #: The clearance (m) of the move flown, or of the best move for ``turn``.
    clearance_m: float


class Reflex:
    """Stateful (it remembers the side of a turn in progress): one per flight, :meth:`reset` between."""

    def __init__(self, cfg: ReflexConfig | None = None, grid: ActionGrid | None = None) -> None:
        self.cfg = cfg or ReflexConfig()
        self.grid = grid or ActionGrid()
        self._windows: dict[tuple[int, int], list[tuple[int, int, int, int]]] = {}
        self._rays: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._sign = 0
        self._turns = 0
        #: How often each kind happened since the last reset.
        self.counts: dict[str, int] = dict.fromkeys(("pass", "veto", "turn", "forced"), 0)
        # The memory: earlier frames' near points (east, north, up in m, in the memory's own frame),
        # the camera's pose there (east, north, up, yaw in radians clockwise from north), and the
        # last decision's points and result until it is reported flown.
        self._memory: deque[np.ndarray] = deque(maxlen=max(1, self.cfg.memory_frames))
        self._pose = np.zeros(4)
        self._pending: tuple[np.ndarray, Reflexed] | None = None
        self._pixel_rays: dict[tuple[int, int], np.ndarray] = {}
        self._rank: dict[tuple[int, int], np.ndarray] = {}
        #: Per move, its unit direction in the camera frame (x right, y up, z ahead).
        self._dirs = self._move_directions()
        self._reach = self._memory_reach()
        self._box = self._memory_box()

    def reset(self) -> None:
        self._sign = 0
        self._turns = 0
        self.counts = dict.fromkeys(self.counts, 0)
        self.forget()

    def forget(self) -> None:
        """Drop the memory (the vehicle moved in a way the reflex did not see: a hold, a take-over)."""
        self._memory.clear()
        self._pose = np.zeros(4)
        self._pending = None

    def flown(self, climb_m: float | None = None) -> None:
        """The last decision was flown as returned (its move, or its turn in place): remember its
        frame's near points and move the memory by it; ``climb_m``: the climb the vehicle was told
        when it differs from the grid's (clipped to the height envelope). Unreported, the next
        decision forgets."""
        if self._pending is None:
            return
        points, r = self._pending
        self._pending = None
        self._memory.append(points)
        if r.kind == "turn":
            yaw_deg, forward_m, climb_m = float(r.turn_deg), 0.0, 0.0
        else:
            m = self.grid.decode(r.action)
            yaw_deg, forward_m = float(m.yaw_deg), m.forward_cm / 100.0
            climb_m = m.climb_cm / 100.0 if climb_m is None else climb_m
        yaw = self._pose[3] + math.radians(yaw_deg)
        self._pose += (forward_m * math.sin(yaw), forward_m * math.cos(yaw), climb_m, 0.0)
        self._pose[3] = yaw

    @property
    def remembered(self) -> int:
        """Frames in the memory now."""
        return len(self._memory)

    def _windows_for(self, h: int, w: int) -> list[tuple[int, int, int, int]]:
        """Per move, the pixel window (v0, v1, u0, u1) around its direction in an h x w image."""
        key = (h, w)
        if key not in self._windows:
            g, half = self.grid, self.cfg.window_deg
            fx = (w / 2) / math.tan(math.radians(HFOV_DEG / 2))
            fy = (h / 2) / math.tan(math.radians(VFOV_DEG / 2))
            wins = []
            for a in range(g.n_actions):
                m = g.decode(a)
                psi, theta = (m.col - g.centre) * g.d_psi_deg, m.climb_deg
                u0 = w / 2 + fx * math.tan(math.radians(psi - half))
                u1 = w / 2 + fx * math.tan(math.radians(psi + half))
                v0 = h / 2 - fy * math.tan(math.radians(theta + half))
                v1 = h / 2 - fy * math.tan(math.radians(theta - half))
                wins.append((max(0, int(v0)), min(h, math.ceil(v1)), max(0, int(u0)), min(w, math.ceil(u1))))
            self._windows[key] = wins
        return self._windows[key]

    def _corridor_for(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per move and pixel of an h x w z-depth image (float32): ``along``, a point's distance
        along the move's line per metre of z-depth (the pixel's ray (x/z, y/z, 1) on the move's unit
        direction), and ``reach``, the z-depth under which the point lies within ``body_radius_m``
        of that line (ahead of the vehicle); and per move ``k``, the rank of the nearest point that
        is its clearance (``percentile`` of its window's pixel count, as the window's own measure)."""
        key = (h, w)
        if key not in self._rays:
            ray = self._rays_for(h, w)
            along = self._dirs @ ray.T  # (moves, pixels)
            off = np.sqrt(np.maximum((ray * ray).sum(1)[None, :] - along**2, 0.0))
            with np.errstate(divide="ignore"):
                reach = np.where(along > 0, self.cfg.body_radius_m / off, 0.0)
            self._rays[key] = (along.astype(np.float32), reach.astype(np.float32), self._ranks(h, w))
        return self._rays[key]

    def _rays_for(self, h: int, w: int) -> np.ndarray:
        """Per pixel of an h x w image (row-major), its ray (x/z right, y/z up, 1): times the
        pixel's z-depth, the point it sees."""
        if (h, w) not in self._pixel_rays:
            fx = (w / 2) / math.tan(math.radians(HFOV_DEG / 2))
            fy = (h / 2) / math.tan(math.radians(VFOV_DEG / 2))
            x = (np.arange(w) + 0.5 - w / 2) / fx  # right
            y = (h / 2 - np.arange(h) - 0.5) / fy  # up
            rays = np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((h, w))), -1).reshape(-1, 3)
            self._pixel_rays[h, w] = rays
        return self._pixel_rays[h, w]

    def _move_directions(self) -> np.ndarray:
        g = self.grid
        dirs = []
        for a in range(g.n_actions):
            m = g.decode(a)
            psi, theta = math.radians((m.col - g.centre) * g.d_psi_deg), math.radians(m.climb_deg)
            dirs.append((math.cos(theta) * math.sin(psi), math.sin(theta), math.cos(theta) * math.cos(psi)))
        return np.asarray(dirs)

    def _ranks(self, h: int, w: int) -> np.ndarray:
        """Per move, the rank of the nearest point that is a point set's clearance: the
        ``percentile`` share of its window's pixel count, as the window's own measure."""
        if (h, w) not in self._rank:
            sizes = np.array([(v1 - v0) * (u1 - u0) for v0, v1, u0, u1 in self._windows_for(h, w)])
            self._rank[h, w] = np.maximum(1, np.floor(sizes * self.cfg.percentile / 100.0)).astype(int)
        return self._rank[h, w]

    def _camera_points(self, depth: np.ndarray) -> np.ndarray:
        """The near pixels of an H x W z-depth image as points (x right, y up, z ahead; m):
        those a few steps could bring beside the body."""
        near = self.cfg.guard_m + self.cfg.memory_frames * self.grid.step_m + self.cfg.memory_radius_m
        flat = depth.ravel()
        # NaN and +-inf fail both tests: unknown or "no return" depth is never remembered.
        i = np.flatnonzero((flat > 0) & (flat < near))
        return self._rays_for(*depth.shape)[i] * flat[i].astype(np.float64)[:, None]

    def _to_memory(self, p: np.ndarray) -> np.ndarray:
        """Camera points at the current pose -> the memory's frame (east, north, up)."""
        e, n, up, yaw = self._pose
        c, s = math.cos(yaw), math.sin(yaw)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        return np.stack((e + x * c + z * s, n - x * s + z * c, up + y), -1)

    def _to_camera(self, q: np.ndarray) -> np.ndarray:
        """Memory-frame points -> the camera frame at the current pose."""
        e, n, up, yaw = self._pose
        c, s = math.cos(yaw), math.sin(yaw)
        de, dn = q[:, 0] - e, q[:, 1] - n
        return np.stack((de * c - dn * s, q[:, 2] - up, de * s + dn * c), -1)

    def _memory_reach(self) -> float:
        """How far (m) from the camera a point outside the view can still lie within
        ``memory_radius_m`` of a move's line: every move points into the view, so a point outside
        it is at least the smallest angle between a move's direction and the view's four sides
        away from that direction, and its distance from the line is its range times that sine."""
        h, v = math.radians(HFOV_DEG / 2), math.radians(VFOV_DEG / 2)
        sides = np.array(
            [(math.cos(h), 0, -math.sin(h)), (math.cos(h), 0, math.sin(h)),
             (0, math.cos(v), -math.sin(v)), (0, math.cos(v), math.sin(v))]
        )  # fmt: skip
        margin = float(np.arcsin(np.abs(self._dirs @ sides.T)).min())
        return self.cfg.memory_radius_m / math.sin(margin) if margin > 1e-3 else math.inf

    def _memory_box(self) -> tuple[float, float]:
        """The lateral and vertical bounds (m) of every move's corridor out to ``_memory_reach``:
        the floor below and walls well to the side never need the 49 lines (most of the points)."""
        d, r, reach = self._dirs, self.cfg.memory_radius_m, self._reach
        return r + reach * float(np.abs(d[:, 0]).max()), r + reach * float(np.abs(d[:, 1]).max())

    def remembered_points(self) -> np.ndarray:
        """The memory's points in the camera frame at the current pose (x right, y up, z ahead;
        m), in view or not: (N, 3)."""
        if not self._memory:
            return np.zeros((0, 3))
        return self._to_camera(np.concatenate(list(self._memory)))

    def remembered_clearances(self, shape: tuple[int, int]) -> np.ndarray:
        """Per move (49), the clearance the memory gives it (+inf: none): the ``k``-th nearest
        distance along the move of the remembered points now outside the view that lie within
        ``memory_radius_m`` of its line (``shape``: the depth image's, for ``k``)."""
        out = np.full(self.grid.n_actions, np.inf)
        p = self.remembered_points()
        tx, ty = math.tan(math.radians(HFOV_DEG / 2)), math.tan(math.radians(VFOV_DEG / 2))
        # Inside the view the current frame measures it again, better: only what left the view;
        # and of that only what is near enough to be within the radius of some move's line.
        gone = (p[:, 2] <= 0) | (np.abs(p[:, 0]) > p[:, 2] * tx) | (np.abs(p[:, 1]) > p[:, 2] * ty)
        reach, (bx, by) = self._reach, self._box
        p = p[gone & ((p * p).sum(1) < reach**2) & (np.abs(p[:, 0]) < bx) & (np.abs(p[:, 1]) < by)]
        if not len(p):
            return out
        r = self.cfg.memory_radius_m
        along = self._dirs @ p.T  # (moves, points)
        off2 = (p * p).sum(1)[None, :] - along**2
        # Ahead of the body only: flying away from a point beside or behind it never meets it.
        dist = np.where((off2 < r * r) & (along > 0), along, np.inf)
        k = np.minimum(self._ranks(*shape), dist.shape[1])
        kmax = int(k.max())
        nearest = np.sort(np.partition(dist, kmax - 1, axis=1)[:, :kmax], axis=1)
        return np.asarray(nearest[np.arange(len(k)), k - 1])

    def clearances(self, depth_m: np.ndarray) -> np.ndarray:
        """Per move (49), the ``percentile`` of ``depth_m`` (metres, H x W z-depth over the camera's
        FOV) in its window; with ``body_radius_m``, the nearer of that and the body's corridor: the
        ``k``-th nearest distance along the move of the points ahead within ``body_radius_m`` of its
        line (none: the corridor is clear as far as the image shows). Unknown depth (NaN) counts
        as near, "no return" (+inf) as far."""
        d = np.asarray(depth_m, dtype=np.float32)
        if d.ndim != 2:
            raise ValueError(f"the reflex needs an H x W metric depth image, got shape {d.shape}")
        d = np.nan_to_num(d, nan=0.0, posinf=1e6, neginf=0.0)
        out = np.zeros(self.grid.n_actions)
        for a, (v0, v1, u0, u1) in enumerate(self._windows_for(*d.shape)):
            win = d[v0:v1, u0:u1]
            out[a] = percentile_linear(win.ravel(), self.cfg.percentile) if win.size else 0.0
        if self.cfg.body_radius_m > 0:
            along, reach, k = self._corridor_for(*d.shape)
            z = d.reshape(1, -1)
            dist = np.full(along.shape, np.inf, np.float32)
            np.multiply(z, along, out=dist, where=z < reach)
            kmax = int(k.max())
            nearest = np.sort(np.partition(dist, kmax - 1, axis=1)[:, :kmax], axis=1)
            out = np.minimum(out, nearest[np.arange(len(k)), k - 1])
        return out

    def __call__(self, action: int, probs: np.ndarray, depth_m: np.ndarray) -> Reflexed:
        """What to fly for the policy's ``action`` (and its ``probs``) on this frame's metric depth.
        With a memory, report the result flown (:meth:`flown`) before the next call."""
        if not self.cfg.memory_frames:
            return self._decide(action, probs, self.clearances(depth_m))
        if self._pending is not None:
            self.forget()  # the last decision was not flown: where the vehicle is now is unknown
        d = np.asarray(depth_m, dtype=np.float32)
        c = np.minimum(self.clearances(d), self.remembered_clearances(d.shape))
        r = self._decide(action, probs, c)
        self._pending = (self._to_memory(self._camera_points(d)), r)
        return r

    def _decide(self, action: int, probs: np.ndarray, c: np.ndarray) -> Reflexed:
        # Turning: near walls read far, so a turn may be asked to end on a clearer move.
        turning = self._sign != 0 and self.cfg.exit_guard_m is not None
        ok = c >= (self.cfg.exit_guard_m if turning else self.cfg.guard_m)
        if ok[action]:
            return self._done(Reflexed("pass", int(action), 0, float(c[action])))
        if ok.any():
            a = int(np.argmax(np.where(ok, np.asarray(probs, dtype=np.float64), -1.0)))
            return self._done(Reflexed("veto", a, 0, float(c[a])))
        if self._turns >= self.cfg.max_turns:
            a = int(np.argmax(c))
            return self._done(Reflexed("forced", a, 0, float(c[a])))
        if self._sign == 0:
            # The side that reads clearer: the best clearance of each column, averaged per side.
            cols = c.reshape(self.grid.steps, self.grid.steps).max(axis=0)
            k = self.grid.centre
            self._sign = 1 if cols[k + 1 :].mean() > cols[:k].mean() else -1
        self._turns += 1
        self.counts["turn"] += 1
        return Reflexed("turn", int(action), self._sign * self.cfg.turn_deg, float(c.max()))

    def _done(self, r: Reflexed) -> Reflexed:
        self._sign = 0
        self._turns = 0
        self.counts[r.kind] += 1
        return r


def percentile_linear(x: np.ndarray, q: float) -> float:
    """``np.percentile(x, q)`` (its default, linear interpolation) for a 1-D array, by a partial
    sort of the two order statistics it needs: the same value to float32 rounding (this one
    interpolates in float64), at a sixth of the cost on the reflex's 49 small windows per decision
    (np.percentile's per-call overhead made them 5.5 ms on the metric student's 48x64 output)."""
    n = x.size
    pos = (n - 1) * q / 100.0
    k = math.floor(pos)
    if k >= n - 1:
        return float(np.max(x))
    part = np.partition(x, (k, k + 1))
    lo, hi = float(part[k]), float(part[k + 1])
    return lo + (hi - lo) * (pos - k)


class KeepLast:
    """A depth backend that keeps its last estimate: the reflex reads the depth the view was made from."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", "?")
        self.kind = inner.kind
        self.span_min = inner.span_min
        self.last: np.ndarray | None = None

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        self.last = None  # a failed estimate must not leave the previous frame's depth behind
        self.last = np.asarray(self.inner.estimate(rgb))
        return self.last

    def __getattr__(self, name: str) -> Any:
        # Anything else the pilot asks of a backend (device, close, ...) is the inner one's.
        return getattr(self.inner, name)


def needs_metric(depth: Any, what: str) -> None:
    """Refuse (ValueError, at start) a depth backend the reflex cannot read metres from."""
    kind = getattr(depth, "kind", None)
    if kind != "metric":
        raise ValueError(
            f"the reflex reads metres: {what} gives {kind!r} depth. Use a metric backend "
            "(--depth student --depth-model models/student/metric.safetensors, or --depth sim-truth), "
            "or fly without the reflex (--no-reflex)"
        )
