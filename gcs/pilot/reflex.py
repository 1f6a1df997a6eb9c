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

A turn in place is a plain Tello ``cw``/``ccw`` in step mode, and an ``rc`` with only yaw in rc
mode (``shared.grid.ActionGrid.turn_commands`` / ``turn_rc``); the simulator env does the same
(``MavNavEnv.turn``), so ``gcs eval --reflex`` measures what ``gcs fly --reflex`` flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from shared.camera import HFOV_DEG, VFOV_DEG
from shared.grid import ActionGrid

ReflexKind = Literal["pass", "veto", "turn", "forced"]


@dataclass(frozen=True)
class ReflexConfig:
    """The reflex's settings (``gcs fly --reflex``, ``gcs eval --reflex``)."""

    #: A move whose clearance is under this (m) is blocked (1.0: chosen on tuning layouts, over 0.8,
    #: by docs/results/reflex/SELECTION.md).
    guard_m: float = 1.0
    #: One turn in place (whole degrees, as the Tello's ``cw``/``ccw`` take them).
    turn_deg: int = 20
    #: Turns in a row before the clearest move is flown anyway (18 x 20 = a full circle).
    max_turns: int = 18
    #: Half width of a move's window, in degrees either side of its direction.
    window_deg: float = 11.0
    #: The percentile of the window's depth that is its clearance (5: a few near pixels count).
    percentile: float = 5.0

    def __post_init__(self) -> None:
        if not self.guard_m > 0:
            raise ValueError(f"guard_m must be > 0 m, got {self.guard_m}")
        if not 1 <= self.turn_deg <= 360:
            raise ValueError(f"turn_deg must be 1..360 (a Tello cw/ccw), got {self.turn_deg}")
        if self.max_turns < 1:
            raise ValueError(f"max_turns must be >= 1, got {self.max_turns}")
        if not 0 < self.window_deg < 90:
            raise ValueError(f"window_deg must be in (0, 90), got {self.window_deg}")
        if not 0 <= self.percentile <= 100:
            raise ValueError(f"percentile must be 0..100, got {self.percentile}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReflexConfig:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown reflex setting(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


def reflex_config(guard_m: float, flag: str = "--reflex-guard-m") -> ReflexConfig:
    """The reflex's settings from a command line's guard: a bad value is refused (ValueError) in
    the words of the flag that gave it (``gcs fly``, ``gcs eval`` and ``gcs eval-sitl`` share it)."""
    try:
        return ReflexConfig(guard_m=guard_m)
    except ValueError as e:
        raise ValueError(f"{flag} {guard_m}: the reflex's {e}") from None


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
        self._sign = 0
        self._turns = 0
        #: How often each kind happened since the last reset.
        self.counts: dict[str, int] = dict.fromkeys(("pass", "veto", "turn", "forced"), 0)

    def reset(self) -> None:
        self._sign = 0
        self._turns = 0
        self.counts = dict.fromkeys(self.counts, 0)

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

    def clearances(self, depth_m: np.ndarray) -> np.ndarray:
        """Per move (49), the ``percentile`` of ``depth_m`` (metres, H x W over the camera's FOV)
        in its window. Unknown depth (NaN) counts as near, "no return" (+inf) as far."""
        d = np.asarray(depth_m, dtype=np.float32)
        if d.ndim != 2:
            raise ValueError(f"the reflex needs an H x W metric depth image, got shape {d.shape}")
        d = np.nan_to_num(d, nan=0.0, posinf=1e6, neginf=0.0)
        out = np.zeros(self.grid.n_actions)
        for a, (v0, v1, u0, u1) in enumerate(self._windows_for(*d.shape)):
            win = d[v0:v1, u0:u1]
            out[a] = percentile_linear(win.ravel(), self.cfg.percentile) if win.size else 0.0
        return out

    def __call__(self, action: int, probs: np.ndarray, depth_m: np.ndarray) -> Reflexed:
        """What to fly for the policy's ``action`` (and its ``probs``) on this frame's metric depth."""
        c = self.clearances(depth_m)
        ok = c >= self.cfg.guard_m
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
