"""The policy's view: one function turns any depth source into the 128x128 policy input.

Input is metric depth (metres; the simulator) or relative inverse depth (Depth Anything, the
student: their raw output). Output is relative inverse depth in [0, 1]: 1 = nearest in this
frame, 0 = farthest, ``v = clip((inv - p2) / max(p98 - p2, span_min), 0, 1)``. The 4:3 image is
squashed to 128x128 (full field of view), the same way for every source.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import cv2
import numpy as np

VIEW_SIZE = 128
DepthKind = Literal["metric", "inverse"]
#: Metric depth below this is treated as this (m); keeps 1/d finite at contact.
MIN_METRIC_M = 0.05
#: Minimum span for metric sources, in 1/m: a wall 3-4 m away everywhere stays nearly flat.
METRIC_SPAN_MIN = 0.05


@dataclass(frozen=True)
class ViewContract:
    """What a trained policy saw; recorded in every policy file and checked at load."""

    size: int = VIEW_SIZE
    normalisation: str = "inverse-p2-p98"
    low_pct: float = 2.0
    high_pct: float = 98.0
    resize: str = "squash-area"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


DEFAULT_CONTRACT = ViewContract()


def resize_to_view(img: np.ndarray, size: int = VIEW_SIZE) -> np.ndarray:
    """Squash an image (any aspect) to size x size: area averaging down, bilinear up."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    interp = cv2.INTER_AREA if (h >= size and w >= size) else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def to_inverse(depth: np.ndarray, kind: DepthKind) -> np.ndarray:
    """Inverse depth (float32): 1/m for metric input (non-finite or <= 0 = infinitely far)."""
    d = np.asarray(depth, dtype=np.float32)
    if kind == "inverse":
        return np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    if kind != "metric":
        raise ValueError(f"unknown depth kind {kind!r}")
    inv = np.zeros_like(d)
    good = np.isfinite(d) & (d > 0)
    inv[good] = 1.0 / np.maximum(d[good], MIN_METRIC_M)
    return inv


def depth_to_view(
    depth: np.ndarray,
    kind: DepthKind,
    span_min: float,
    size: int = VIEW_SIZE,
    contract: ViewContract = DEFAULT_CONTRACT,
) -> np.ndarray:
    """The policy view, float32 (size, size) in [0, 1]."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be 2-D (H, W), got shape {depth.shape}")
    if span_min <= 0:
        raise ValueError("span_min must be > 0")
    inv = resize_to_view(to_inverse(depth, kind), size)
    lo, hi = np.percentile(inv, [contract.low_pct, contract.high_pct])
    span = max(float(hi - lo), span_min)
    out = (inv - np.float32(lo)) / np.float32(span)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)


def view_to_uint8(view: np.ndarray) -> np.ndarray:
    """The wire and rollout-buffer form: uint8 0..255."""
    return np.round(np.clip(view, 0.0, 1.0) * 255.0).astype(np.uint8)


def view_from_uint8(view: np.ndarray) -> np.ndarray:
    return view.astype(np.float32) / 255.0
