"""The baseline pilot: steer to the centre of the largest free region of the relative view.

Free space is what the reward calls free on a relative view (``view <= tau_far``, i.e. the far
pixels: :func:`shared.reward.free_mask_relative`), so this is the policy that greedily maximises
the paper's reward one step ahead. The region's centroid, in view pixels, becomes a bearing
(horizontal and vertical angle from the optical axis, the view spans the camera's full field of
view) and the bearing picks the nearest grid cell. No free region: turn as hard as the grid allows
towards the farther half of the view, level.

The probabilities it reports are a softmax over cells by distance to the chosen bearing, so the
decision message has the same shape as a learnt policy's.
"""

from __future__ import annotations

import numpy as np

from shared.grid import ActionGrid
from shared.reward import DEFAULT_MIN_AREA, DEFAULT_TAU_FAR, free_mask_relative, largest_free_region
from shared.view import view_from_uint8


class HeuristicPolicy:
    """``act(view_u8) -> (action, probs)``, the same interface as :class:`gcs.policy.files.Policy`."""

    name = "heuristic"
    contract = None

    def __init__(
        self,
        grid: ActionGrid | None = None,
        tau_far: float = DEFAULT_TAU_FAR,
        min_area: int = DEFAULT_MIN_AREA,
        temperature_cells: float = 0.5,
    ) -> None:
        self.grid = grid or ActionGrid()
        self.tau_far = tau_far
        self.min_area = min_area
        self.temperature = temperature_cells
        n = self.grid.steps
        rows, cols = np.divmod(np.arange(n * n), n)
        self._rows = rows.astype(np.float32)
        self._cols = cols.astype(np.float32)

    def target_cell(self, view: np.ndarray) -> tuple[float, float]:
        """(row, col) on the grid, fractional, that points at the free-space centre."""
        g = self.grid
        h, w = view.shape
        free = largest_free_region(free_mask_relative(view, self.tau_far), self.min_area)
        if free.centre is None:
            # Nothing free: turn hard towards the farther half (smaller view value = farther).
            left, right = float(view[:, : w // 2].mean()), float(view[:, w // 2 :].mean())
            col = 0.0 if left < right else float(g.steps - 1)
            return float(g.centre), col
        cx, cy = free.centre
        yaw_deg = (cx / (w - 1) - 0.5) * g.hfov_deg
        up_deg = (0.5 - cy / (h - 1)) * g.vfov_deg
        col = g.centre + yaw_deg / g.d_psi_deg
        row = g.centre - up_deg / g.d_theta_deg
        top = float(g.steps - 1)
        return float(np.clip(row, 0.0, top)), float(np.clip(col, 0.0, top))

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        view = view_from_uint8(np.asarray(view_u8).reshape(view_u8.shape[-2:]))
        row, col = self.target_cell(view)
        d2 = (self._rows - row) ** 2 + (self._cols - col) ** 2
        logits = -d2 / max(self.temperature, 1e-3)
        p = np.exp(logits - logits.max())
        p = (p / p.sum()).astype(np.float32)
        action = round(row) * self.grid.steps + round(col)
        if rng is not None:
            action = int(rng.choice(len(p), p=p))
        return action, p
