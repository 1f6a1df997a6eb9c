"""Fit the simulator's estimator-error model from a depth estimator's measured errors.

The simulator's env (``sim.env.EstimatorError``, set through its ``randomisation`` setting)
distorts true inverse depth ``t`` (1/m, at the render size, 128x96 by default) per frame as
``max(scale * (G(t) ** gamma + shift * median + noise_std * span * n), 0)``, where ``G`` is a
Gaussian blur of ``blur_px``, ``log scale ~ N(0, scale_std)``, ``shift ~ N(0, shift_std)``,
``log gamma ~ N(gamma_mean, gamma_std)``, ``median`` and ``span`` (p98 - p2) are those of
``G(t) ** gamma``, and ``n`` is a unit-variance Gaussian field whose autocorrelation falls to 1/e
at ``noise_corr_px``. We fit exactly those numbers from the estimator's output ``p`` on held-out
frames: for each blur sigma on a grid, each frame's best ``gamma`` (grid) and least-squares
``a, b`` in ``p ~ a * G(t) ** gamma + b``; the sigma with the smallest residual, judged in units
of the frame's p2-p98 span (the view's own normalisation), wins. Then, with robust statistics
(medians; spreads 1.4826 x the median absolute deviation): ``gamma_mean`` is the median of
``log gamma`` and ``gamma_std`` its spread about that median; ``scale_std`` is the spread of
``log a`` about its median (the mean is the output's arbitrary unit); ``shift_std`` is that of
``shift = (b / a) / median(G(t) ** gamma)`` about 0 (its median, ``shift_median``, is reported
only: the env's shift is zero-mean). The residual ``((p - b) / a - G(t) ** gamma) / span`` left
after all that is ``noise_std`` (per pixel, per frame RMS, median over frames: in units of the
view's 0..1 range) and ``noise_corr_px`` its 1/e correlation length.

For a metric estimator (``output="metric"``: ``p`` is inverse depth in 1/m) the unit is not
arbitrary and the offset means something: the model also carries ``scale_mean`` (the median of
``log a``) and ``shift_mean`` (``shift_median``), and says ``output: "metric"``, so the env makes
its views from ``1 / p`` metres and version 2 of the view can train on it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gcs.depth.base import DEPTH_OUTPUTS
from gcs.depth.data import MAX_VALID_M, MIN_VALID_M

BLUR_GRID = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
GAMMA_GRID = tuple(float(g) for g in np.exp(np.linspace(-1.0, 1.0, 21)))
#: MAD -> standard deviation for a normal distribution.
MAD_TO_STD = 1.4826


@dataclass
class ErrorModel:
    """The fitted numbers; ``estimator`` is what ``sim.env.EstimatorError(**...)`` takes."""

    blur_px: float
    scale_std: float
    shift_std: float
    gamma_std: float
    noise_std: float
    noise_corr_px: float
    shift_median: float
    log_gamma_median: float
    frames: int
    render_hw: tuple[int, int]
    residual_by_blur: dict[str, float] = field(default_factory=dict)
    #: The estimator's output: "inverse" (relative) or "metric" (1/m).
    output: str = "inverse"
    log_scale_median: float = 0.0

    def estimator(self) -> dict[str, float | str]:
        body: dict[str, float | str] = {
            "blur_px": round(self.blur_px, 3),
            "scale_std": round(self.scale_std, 4),
            "shift_std": round(self.shift_std, 4),
            "gamma_std": round(self.gamma_std, 4),
            "gamma_mean": round(self.log_gamma_median, 4),
            "noise_std": round(self.noise_std, 4),
            "noise_corr_px": round(self.noise_corr_px, 1),
        }
        if self.output == "metric":
            # A metric estimator's bias is part of its error (a relative one's scale is arbitrary).
            body.update(
                output="metric",
                scale_mean=round(self.log_scale_median, 4),
                shift_mean=round(self.shift_median, 4),
            )
        return body

    def to_json(self, source: str) -> dict[str, Any]:
        """``estimator`` (the env's fields) plus the fit's details under ``fit`` (for reports)."""
        return {"estimator": self.estimator(), "fit": {"source": source, **asdict(self)}}

    def save(self, path: Path, source: str) -> Path:
        """Write ``path`` (``{"estimator": {...}}`` only) and ``<stem>_fit.json`` beside it.

        ``path`` is a complete settings file for the env: ``sim.env.Randomisation.coerce`` reads
        it as is (it rejects unknown keys, hence the fit's details in their own file).
        """
        body = self.to_json(source)
        path.write_text(json.dumps({"estimator": body["estimator"]}, indent=2) + "\n")
        fit = path.with_name(path.stem + "_fit.json")
        fit.write_text(json.dumps(body, indent=2) + "\n")
        return fit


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


def fit_error_model(
    preds: np.ndarray, depth: np.ndarray, max_frames: int = 300, seed: int = 0, output: str = "inverse"
) -> ErrorModel:
    """Fit from raw predictions (N, h, w) and metric truth (N, H, W) at the render size.

    ``output``: what ``preds`` are, ``"inverse"`` (relative inverse depth) or ``"metric"`` (1/m).
    """
    if output not in DEPTH_OUTPUTS:
        raise ValueError(f"output must be 'inverse' or 'metric', got {output!r}")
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
            lo, hi = np.percentile(x, [2.0, 98.0])
            # Judge the fit in units of the frame's p2-p98 span, the view's own normalisation:
            # relative to the median instead, a tiny gamma (everything near 1) would always win.
            rel = ((pv - b) / a - x) / max(float(hi - lo), 1e-9)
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
    # Robust spreads (MAD-based): shift and gamma trade off on some frames and give heavy tails
    # that an RMS would turn into an error model far worse than the typical frame. The env's
    # shift is zero-mean, so it is measured about 0; log gamma has a mean in the env
    # (gamma_mean, its median here), so its spread is about that median, not counted twice; the
    # scale's mean is the output's arbitrary unit, so it is measured about its median.
    log_a = np.log(a)
    log_g = np.log(gam)
    return ErrorModel(
        blur_px=float(sigma),
        scale_std=float(MAD_TO_STD * np.median(np.abs(log_a - np.median(log_a)))),
        shift_std=float(MAD_TO_STD * np.median(np.abs(shift))),
        gamma_std=float(MAD_TO_STD * np.median(np.abs(log_g - np.median(log_g)))),
        noise_std=float(np.median(err)),
        noise_corr_px=float(np.median(lengths)) if lengths else 0.0,
        shift_median=float(np.median(shift)),
        log_gamma_median=float(np.median(log_g)),
        frames=len(fits),
        render_hw=(int(h), int(w)),
        residual_by_blur={f"{s:g}": round(e, 5) for s, e in mean_err.items()},
        output=output,
        log_scale_median=float(np.median(log_a)),
    )
