"""The trivial baselines flown beside every policy: ``random`` and ``straight``, one implementation.

``gcs eval`` (``gcs.evaluation.runner``), the docs' tables and the arenas report fly these, so
"random" means the same flights everywhere:

- :class:`RandomActor`: uniform over the grid's actions, from its own generator. The evaluation
  calls :meth:`RandomActor.restart` with the base seed at the start of each arena, so every arena
  draws the same sequence and run ``i`` continues the draws where run ``i - 1`` ended (runs are
  flown in order: the draws of a run depend on how long the runs before it flew).
- :class:`StraightActor`: always the grid's centre cell, straight ahead.

The free-space ``heuristic`` baseline is the pilot's own (``gcs.pilot.heuristic``). Both actors
have the pilot's interface ``act(view_u8, rng=None) -> (action, probs)``; light (numpy only).
"""

from __future__ import annotations

import numpy as np

from shared.grid import ActionGrid


class RandomActor:
    """Uniform over the grid's actions, from its own seeded generator (module docstring)."""

    name = "random"

    def __init__(self, seed: int = 0, n_actions: int | None = None) -> None:
        self.n = n_actions if n_actions is not None else ActionGrid().n_actions
        self.restart(seed)

    def restart(self, seed: int) -> None:
        """Start the draws again from ``seed`` (the evaluation does at each arena)."""
        self.rng = np.random.default_rng(seed)

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        return int(self.rng.integers(self.n)), np.full(self.n, 1.0 / self.n, np.float32)


class StraightActor:
    """Always the centre cell: fly straight ahead."""

    name = "straight"

    def __init__(self, grid: ActionGrid | None = None) -> None:
        self.grid = grid or ActionGrid()

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        p = np.zeros(self.grid.n_actions, np.float32)
        a = self.grid.straight_action
        p[a] = 1.0
        return a, p
