"""The standard relative-depth protocol: scale-and-shift alignment in inverse depth, then AbsRel, delta.

A metric prediction (inverse depth in 1/m, a metric student's output) is also scored *without*
alignment (``align=False``): the same AbsRel and delta1 on the prediction as it is, so the error
of its scale counts too.

For a prediction ``p`` (relative inverse depth) and metric truth ``d`` (m): solve
``min_{s,t} sum (s p + t - 1/d)^2`` over valid pixels, turn the aligned inverse depth back into
depth (clamped to the truth's range, as MiDaS and Depth Anything evaluations do), then
``AbsRel = mean |d_hat - d| / d`` and ``delta1 = mean(max(d_hat/d, d/d_hat) < 1.25)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Truth depth outside this band (m) is not scored (the simulator's near/far planes).
MIN_DEPTH_M = 0.1
MAX_DEPTH_M = 30.0


def align_scale_shift(
    pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None
) -> tuple[float, float]:
    """Least-squares (s, t) with ``s * pred + t ~ target`` over ``mask``."""
    p = pred[mask] if mask is not None else pred.ravel()
    q = target[mask] if mask is not None else target.ravel()
    p = p.astype(np.float64)
    q = q.astype(np.float64)
    a = np.stack([p, np.ones_like(p)], axis=1)
    (s, t), *_ = np.linalg.lstsq(a, q, rcond=None)
    return float(s), float(t)


@dataclass
class FrameScore:
    abs_rel: float
    delta1: float
    scale: float
    shift: float


def at_truth_size(pred_inv: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A prediction at the truth's (h, w): bilinear in inverse depth (float32), as it is when it
    is that size already."""
    h, w = hw
    if pred_inv.shape != (h, w):
        return cv2.resize(pred_inv.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return pred_inv


def score_frame(pred_inv: np.ndarray, depth_m: np.ndarray, align: bool = True) -> FrameScore:
    """Score one prediction (any resolution; resized to the truth's) against metric truth.

    ``align=False`` scores a metric inverse depth (1/m) as it is (reported scale 1, shift 0).
    """
    pred_inv = at_truth_size(pred_inv, depth_m.shape)
    valid = np.isfinite(depth_m) & (depth_m > MIN_DEPTH_M) & (depth_m < MAX_DEPTH_M)
    if valid.sum() < 16:
        return FrameScore(float("nan"), float("nan"), float("nan"), float("nan"))
    inv_t = np.zeros_like(depth_m, dtype=np.float64)
    inv_t[valid] = 1.0 / depth_m[valid]
    s, t = align_scale_shift(pred_inv, inv_t, valid) if align else (1.0, 0.0)
    inv_hat = s * pred_inv[valid].astype(np.float64) + t
    inv_hat = np.clip(inv_hat, 1.0 / MAX_DEPTH_M, 1.0 / MIN_DEPTH_M)
    d_hat = 1.0 / inv_hat
    d = depth_m[valid].astype(np.float64)
    abs_rel = float(np.mean(np.abs(d_hat - d) / d))
    delta1 = float(np.mean(np.maximum(d_hat / d, d / d_hat) < 1.25))
    return FrameScore(abs_rel, delta1, s, t)


@dataclass
class Score:
    abs_rel: float
    delta1: float
    frames: int

    def row(self) -> str:
        return f"{self.abs_rel:.3f} | {self.delta1:.3f} | {self.frames}"


def score_many(preds: list[np.ndarray], depths: list[np.ndarray], align: bool = True) -> Score:
    """Mean of per-frame scores (frames with too few valid pixels are skipped); ``align`` as in
    :func:`score_frame`."""
    scores = [score_frame(p, d, align) for p, d in zip(preds, depths, strict=True)]
    good = [s for s in scores if np.isfinite(s.abs_rel)]
    if not good:
        return Score(float("nan"), float("nan"), 0)
    return Score(
        float(np.mean([s.abs_rel for s in good])), float(np.mean([s.delta1 for s in good])), len(good)
    )


#: The near bands (m) :func:`near_read_far` reports: where the pilot's reflex acts (guard 1.25 m).
NEAR_BANDS_M = ((0.1, 0.5), (0.5, 1.0), (1.0, 2.0))
#: Nearer than this is near: the top of the near bands (the metric loss's ``read_far_weight``).
NEAR_M = NEAR_BANDS_M[-1][1]


def near_read_far(
    preds_inv: np.ndarray, depths_m: np.ndarray, factor: float = 1.5
) -> dict[str, dict[str, float]]:
    """How often a metric prediction (inverse depth in 1/m, as it is) reads a near pixel far: per
    band of true depth (:data:`NEAR_BANDS_M`), the share of its pixels estimated more than
    ``factor`` times too far, and the median ratio of estimate to truth. The AbsRel above weighs
    every pixel alike; this is the error that lets the pilot fly into what it passes close by.
    ``read_near`` is the other side, the share estimated more than ``factor`` times too near,
    which makes the pilot's reflex refuse moves that were clear."""
    est = np.stack([at_truth_size(p, depths_m.shape[1:]) for p in preds_inv]).astype(np.float32)
    est = (1.0 / np.maximum(est, 1.0 / MAX_DEPTH_M)).astype(np.float32)
    d = depths_m.astype(np.float32)
    out: dict[str, dict[str, float]] = {}
    for lo, hi in NEAR_BANDS_M:
        m = np.isfinite(d) & (d >= lo) & (d < hi)
        ratio = est[m] / d[m]
        out[f"{lo}-{hi} m"] = {
            "pixels": int(m.sum()),
            "read_far": float(np.mean(ratio > factor)) if m.any() else float("nan"),
            "read_near": float(np.mean(ratio < 1.0 / factor)) if m.any() else float("nan"),
            "median_ratio": float(np.median(ratio)) if m.any() else float("nan"),
        }
    return out
