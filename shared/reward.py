"""Free space and the paper's reward, made precise (see the design).

``R = -10`` on collision; otherwise ``R = 100 / max(d, 1)`` with ``d`` the pixel distance, on the
128x128 view, from the image centre to the centroid of the largest 8-connected free region of at
least ``min_area`` pixels; no such region gives ``R = 0``. Free space comes from metric depth in
the simulator (pixels at least ``free_m`` away, never the noised observation) or, for recorded
real flights, from the normalised view (pixels at most ``tau_far``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.view import VIEW_SIZE, resize_to_view

COLLISION_REWARD = -10.0
REWARD_SCALE = 100.0
DEFAULT_FREE_M = 2.0
DEFAULT_TAU_FAR = 0.2
DEFAULT_MIN_AREA = 32


@dataclass(frozen=True)
class FreeSpace:
    """The largest free region: its centroid (x, y) in view pixels, area, and distance to centre."""

    centre: tuple[float, float] | None
    area: int
    distance_px: float | None


def free_mask_metric(
    depth_m: np.ndarray, free_m: float = DEFAULT_FREE_M, size: int = VIEW_SIZE
) -> np.ndarray:
    """Free pixels of a metric depth image, on the size x size view (non-finite = far = free)."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=np.inf, posinf=np.inf)
    d = np.minimum(d, 1e4)  # cv2.resize needs finite values
    return resize_to_view(d, size) >= free_m


def free_mask_relative(view: np.ndarray, tau_far: float = DEFAULT_TAU_FAR) -> np.ndarray:
    """Free pixels of a normalised view (1 = near): the far ones."""
    return np.asarray(view) <= tau_far


def largest_free_region(mask: np.ndarray, min_area: int = DEFAULT_MIN_AREA) -> FreeSpace:
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    n, _, stats, centroids = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return FreeSpace(None, 0, None)
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = int(np.argmax(areas))
    area = int(areas[best])
    if area < min_area:
        return FreeSpace(None, area, None)
    cx, cy = (float(v) for v in centroids[best + 1])
    h, w = m.shape
    d = float(np.hypot(cx - (w - 1) / 2.0, cy - (h - 1) / 2.0))
    return FreeSpace((cx, cy), area, d)


def reward_from_free(free: FreeSpace, collided: bool) -> float:
    if collided:
        return COLLISION_REWARD
    if free.distance_px is None:
        return 0.0
    return REWARD_SCALE / max(free.distance_px, 1.0)


def reward_metric(
    depth_m: np.ndarray,
    collided: bool,
    free_m: float = DEFAULT_FREE_M,
    min_area: int = DEFAULT_MIN_AREA,
) -> tuple[float, FreeSpace]:
    """The simulator's reward from ground-truth metric depth of the frame after the action."""
    free = largest_free_region(free_mask_metric(depth_m, free_m), min_area)
    return reward_from_free(free, collided), free


def reward_relative(
    view: np.ndarray,
    collided: bool,
    tau_far: float = DEFAULT_TAU_FAR,
    min_area: int = DEFAULT_MIN_AREA,
) -> tuple[float, FreeSpace]:
    """The reward on a normalised view, where only relative depth exists (recorded flights)."""
    free = largest_free_region(free_mask_relative(view, tau_far), min_area)
    return reward_from_free(free, collided), free
