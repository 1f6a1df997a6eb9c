"""Fit the simulator's estimator-error model from a depth estimator's measured errors.

The simulator's env (``sim.env.EstimatorError``, set through its ``randomisation`` setting)
distorts true inverse depth ``t`` (1/m, at the render size, 128x96 by default) per frame as
``max(G_blur(t) ** gamma * scale + shift * median(t), 0)`` with ``log scale ~ N(0, scale_std)``,
``shift ~ N(0, shift_std)`` and ``log gamma ~ N(0, gamma_std)``. We fit exactly those numbers
from the estimator's output ``p`` on held-out frames: for each blur sigma on a grid, each frame's
best ``gamma`` (grid) and least-squares ``a, b`` in ``p ~ a * G(t) ** gamma + b``; the sigma with the
smallest residual wins. Then ``scale_std = std(log a)``, ``shift = (b / a) / median(G(t) ** gamma)``,
``gamma_std = rms(log gamma)``, and the residual left after all that is reported as
``noise_std`` (per pixel, in units of the frame's median inverse depth) with its correlation
length: the env has no per-pixel term today (see the report), so it is stored beside the rest.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gcs.depth.data import MAX_VALID_M, MIN_VALID_M

BLUR_GRID = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0)
GAMMA_GRID = tuple(float(g) for g in np.exp(np.linspace(-0.7, 0.7, 15)))


@dataclass
class ErrorModel:
    """The fitted numbers; ``estimator`` is what ``sim.env.EstimatorError(**...)`` takes."""

    blur_px: float
    scale_std: float
    shift_std: float
    gamma_std: float
    noise_std: float
    noise_corr_px: float
    shift_mean: float
    log_gamma_mean: float
    frames: int
    render_hw: tuple[int, int]
    residual_by_blur: dict[str, float] = field(default_factory=dict)

    def estimator(self) -> dict[str, float]:
        return {
            "blur_px": round(self.blur_px, 3),
            "scale_std": round(self.scale_std, 4),
            "shift_std": round(self.shift_std, 4),
            "gamma_std": round(self.gamma_std, 4),
        }

    def to_json(self, source: str) -> dict[str, Any]:
        """The file's body: ``estimator`` (the env's fields) plus the fit's details under ``fit``.

        ``Randomisation.coerce`` rejects unknown top-level keys, so the env reads ``["estimator"]``.
        """
        return {"estimator": self.estimator(), "fit": {"source": source, **asdict(self)}}

    def save(self, path: Path, source: str) -> None:
        path.write_text(json.dumps(self.to_json(source), indent=2) + "\n")


def _corr_length(res: np.ndarray) -> float:
    """Distance (px) where the residual's autocorrelation falls below 1/e (horizontal and vertical mean)."""
    r = res - res.mean()
    var = float((r * r).mean())
    if var <= 0:
        return 0.0
    lengths = []
    for axis in (0, 1):
        n = r.shape[axis]
        length = float(n)
        for k in range(1, n // 2):
            a = np.take(r, range(0, n - k), axis=axis)
            b = np.take(r, range(k, n), axis=axis)
            if float((a * b).mean()) / var < 1 / np.e:
                length = float(k)
                break
        lengths.append(length)
    return float(np.mean(lengths))


def fit_error_model(preds: np.ndarray, depth: np.ndarray, max_frames: int = 300, seed: int = 0) -> ErrorModel:
    """Fit from raw predictions (N, h, w) and metric truth (N, H, W) at the render size."""
    n = preds.shape[0]
    idx = np.random.default_rng(seed).permutation(n)[: min(n, max_frames)]
    h, w = depth.shape[1:]
    frames = []
    for i in idx:
        d = depth[i].astype(np.float32)
        valid = np.isfinite(d) & (d > MIN_VALID_M) & (d < MAX_VALID_M)
        if valid.mean() < 0.5:
            continue
        t = np.where(valid, 1.0 / np.maximum(d, MIN_VALID_M), 0.0).astype(np.float32)
        p = cv2.resize(preds[i].astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        frames.append((t, p, valid))
    if not frames:
        raise ValueError("no frame with enough valid truth to fit an error model")

    def fit_frame(t: np.ndarray, p: np.ndarray, valid: np.ndarray, sigma: float) -> tuple[float, ...]:
        tb = cv2.GaussianBlur(t, (0, 0), sigma) if sigma > 0 else t
        tv, pv = tb[valid].astype(np.float64), p[valid].astype(np.float64)
        best = (np.inf, 1.0, 1.0, 0.0, 1.0)
        for g in GAMMA_GRID:
            x = tv**g
            a_mat = np.stack([x, np.ones_like(x)], 1)
            (a, b), *_ = np.linalg.lstsq(a_mat, pv, rcond=None)
            if a <= 0:
                continue
            med = float(np.median(x))
            rel = ((pv - b) / a - x) / med
            err = float(np.sqrt(np.mean(rel**2)))
            if err < best[0]:
                best = (err, g, float(a), float(b), med)
        return best

    by_sigma: dict[float, list[tuple[float, ...]]] = {}
    for sigma in BLUR_GRID:
        by_sigma[sigma] = [fit_frame(t, p, v, sigma) for t, p, v in frames]
    mean_err = {s: float(np.mean([f[0] for f in fits if np.isfinite(f[0])])) for s, fits in by_sigma.items()}
    sigma = min(mean_err, key=lambda s: mean_err[s])
    fits = [f for f in by_sigma[sigma] if np.isfinite(f[0])]
    err = np.array([f[0] for f in fits])
    gam = np.array([f[1] for f in fits])
    a = np.array([f[2] for f in fits])
    shift = np.array([(f[3] / f[2]) / f[4] for f in fits])
    # Correlation length of the final residual, on a few frames.
    lengths = []
    for (t, p, v), f in list(zip(frames, by_sigma[sigma], strict=True))[:40]:
        if not np.isfinite(f[0]):
            continue
        tb = cv2.GaussianBlur(t, (0, 0), sigma) if sigma > 0 else t
        res = np.where(v, ((p - f[3]) / f[2] - tb ** f[1]) / f[4], 0.0)
        lengths.append(_corr_length(res))
    return ErrorModel(
        blur_px=float(sigma),
        scale_std=float(np.std(np.log(a))),
        shift_std=float(np.sqrt(np.mean(shift**2))),
        gamma_std=float(np.sqrt(np.mean(np.log(gam) ** 2))),
        noise_std=float(np.median(err)),
        noise_corr_px=float(np.median(lengths)) if lengths else 0.0,
        shift_mean=float(np.mean(shift)),
        log_gamma_mean=float(np.mean(np.log(gam))),
        frames=len(fits),
        render_hw=(int(h), int(w)),
        residual_by_blur={f"{s:g}": round(e, 5) for s, e in mean_err.items()},
    )
