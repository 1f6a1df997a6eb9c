"""Training the student: scale-and-shift-invariant loss in inverse depth, augmentation, evaluation.

The loss is MiDaS's: each map (prediction and target, valid pixels only) is shifted by its
median and divided by its mean absolute deviation, then compared with L1; plus a multi-scale
gradient-matching term on the same normalised maps, which keeps edges sharp. Normalising each
side by its own statistics keeps the sign: the network must output near = large.

``loss="metric"`` trains a *metric* student: the same terms (they teach the shape) plus
``metric_weight`` x the L1 of log inverse depth against the target in 1/m, which teaches the
scale. In the simulator the scale is learnable from one frame: one camera (intrinsics, height
above the floor) and arenas built of doors, rooms and shelves of known sizes. The output is then
inverse depth in 1/m, which version 2 of the view contract needs (``shared.view``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch.nn import functional as F

from gcs.depth.metrics import NEAR_M, Score, score_many
from gcs.depth.student import StudentConfig, StudentNet

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Student training settings (CLI flags of depth-train and depth-distill)."""

    #: Optimiser steps.
    steps: int = 3000
    #: Frames per step.
    batch: int = 32
    #: Peak learning rate (AdamW, one-cycle cosine).
    lr: float = 2e-3
    weight_decay: float = 1e-4
    #: Weight of the gradient-matching term.
    grad_weight: float = 0.5
    #: Wall-clock budget (s); training stops early when it is spent. 0 = no limit.
    time_budget_s: float = 0.0
    seed: int = 0
    #: Start from these weights (distillation starts from the shipped student).
    init: str | None = None
    #: ``ssi``: relative depth (scale and shift free); ``metric``: inverse depth in 1/m (module docstring).
    loss: Literal["ssi", "metric"] = "ssi"
    #: ``metric`` loss: weight of the log-inverse-depth L1 (the scale term).
    metric_weight: float = 1.0
    #: ``metric`` loss: extra weight on reading a near pixel (true depth < :data:`NEAR_M`) too far.
    read_far_weight: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _normalise(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(x - median) / mean|x - median| per image over ``mask`` (N, H, W); 0 where masked out."""
    n = x.shape[0]
    flat, m = x.reshape(n, -1), mask.reshape(n, -1)
    nan = torch.full_like(flat, float("nan"))
    v = torch.where(m, flat, nan)
    med = v.nanmedian(dim=1, keepdim=True).values
    mad = (v - med).abs().nanmean(dim=1, keepdim=True).nan_to_num(1.0).clamp_min(1e-6)
    out = torch.where(m, (flat - med.nan_to_num(0.0)) / mad, torch.zeros_like(flat))
    return out.reshape(x.shape)


def ssi_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, grad_weight: float = 0.5, scales: int = 3
) -> tuple[torch.Tensor, dict[str, float]]:
    """Scale-and-shift-invariant L1 plus gradient matching; pred/target (N, H, W), mask bool."""
    p = _normalise(pred, mask)
    t = _normalise(target, mask)
    mf = mask.float()
    denom = mf.sum().clamp_min(1.0)
    l1 = ((p - t).abs() * mf).sum() / denom
    g = torch.zeros((), dtype=pred.dtype, device=pred.device)
    if grad_weight > 0:
        d, mm = (p - t) * mf, mf
        for _ in range(scales):
            gx = (d[:, :, 1:] - d[:, :, :-1]).abs() * mm[:, :, 1:] * mm[:, :, :-1]
            gy = (d[:, 1:, :] - d[:, :-1, :]).abs() * mm[:, 1:, :] * mm[:, :-1, :]
            g = g + (gx.sum() + gy.sum()) / mm.sum().clamp_min(1.0)
            d = F.avg_pool2d(d[:, None], 2)[:, 0]
            mm = (F.avg_pool2d(mm[:, None], 2)[:, 0] > 0.99).float()
    loss = l1 + grad_weight * g
    return loss, {"ssi_l1": float(l1.detach()), "grad": float(g.detach())}


#: Inverse depth below this (1/m; beyond 1 km) is clamped before the log: softplus can get there.
_LOG_FLOOR = 1e-3


def metric_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    grad_weight: float = 0.5,
    metric_weight: float = 1.0,
    read_far_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """:func:`ssi_loss` (the shape) + ``metric_weight`` x masked mean |log pred - log target| (the scale)
    + ``read_far_weight`` x the masked mean of how far too far a near pixel is read.

    ``pred`` and ``target`` are inverse depth in 1/m. The log makes an error of scale cost the
    same near and far (a 20 % error at 0.5 m and at 10 m), as the view's ``far_ref_m`` test needs.
    The last term is one-sided: it costs reading a pixel nearer than :data:`NEAR_M` too far
    (log pred below log target there), the error the pilot crashes on, and nothing for reading
    it too near, which only makes the reflex careful. Its mean is over all valid pixels, so a frame
    with little near costs little.
    """
    shape, parts = ssi_loss(pred, target, mask, grad_weight)
    mf = mask.float()
    denom = mf.sum().clamp_min(1.0)
    lp = pred.clamp_min(_LOG_FLOOR).log()
    lt = target.clamp_min(_LOG_FLOOR).log()
    log_l1 = ((lp - lt).abs() * mf).sum() / denom
    loss = shape + metric_weight * log_l1
    parts = {**parts, "log_l1": float(log_l1.detach())}
    if read_far_weight > 0:
        near = mf * (target > 1.0 / NEAR_M).float()
        read_far = ((lt - lp).clamp_min(0.0) * near).sum() / denom
        loss = loss + read_far_weight * read_far
        parts["read_far"] = float(read_far.detach())
    return loss, parts


def _to_input(rgb: torch.Tensor, cfg: StudentConfig) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> normalised float (N, 3, H, W), on ``rgb``'s device."""
    x = rgb.permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(cfg.mean, device=rgb.device).view(1, 3, 1, 1)
    std = torch.tensor(cfg.std, device=rgb.device).view(1, 3, 1, 1)
    return (x - mean) / std


def augment(rgb: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric augmentation on float (N, 3, H, W) in [0, 1]: gain, contrast, gamma, colour, noise, blur.

    Geometry is left alone here (flips are applied to the targets too, by the caller): the
    simulator's textures and lights are few, so colour and exposure must not be cues for depth.
    """
    n = rgb.shape[0]

    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=gen)

    x = rgb * u(0.6, 1.4, n, 1, 1, 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.6, 1.4, n, 1, 1, 1) + mean
    x = x * u(0.8, 1.2, n, 3, 1, 1)
    grey = torch.rand(n, generator=gen) < 0.1
    x[grey] = x[grey].mean(dim=1, keepdim=True).expand(-1, 3, -1, -1)
    x = x.clamp(0, 1) ** u(0.7, 1.4, n, 1, 1, 1)
    x = x + torch.randn(x.shape, generator=gen) * u(0.0, 0.04, n, 1, 1, 1)
    blur = torch.rand(n, generator=gen) < 0.2
    if blur.any():
        k = torch.tensor([1.0, 2.0, 1.0]) / 4.0
        k2 = (k[:, None] * k[None, :]).view(1, 1, 3, 3).repeat(3, 1, 1, 1)
        x[blur] = F.conv2d(F.pad(x[blur], (1, 1, 1, 1), mode="replicate"), k2, groups=3)
    return x.clamp(0, 1)


def _lr_at(frac: float, peak: float, warmup: float = 0.05, floor: float = 0.02) -> float:
    """Linear warm-up, then cosine decay to ``floor * peak``, over training progress ``frac`` in [0, 1]."""
    if frac < warmup:
        return peak * max(frac / warmup, 0.01)
    c = 0.5 * (1.0 + math.cos(math.pi * min(1.0, (frac - warmup) / (1.0 - warmup))))
    return peak * (floor + (1.0 - floor) * c)


def train_student(
    rgb: np.ndarray,
    target: np.ndarray,
    mask: np.ndarray,
    tc: TrainConfig,
    net: StudentNet | None = None,
    progress: bool = True,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    device: torch.device | str = "cpu",
) -> tuple[StudentNet, list[dict[str, float]]]:
    """Train on uint8 RGB (N, H, W, 3) and inverse-depth targets (N, H/2, W/2) with masks.

    The network trains on ``device``; batches are drawn and augmented on the CPU (one seeded
    generator, so a seed gives the same batches on any device) and then moved. The returned
    network is back on the CPU, in eval mode.
    """
    device = torch.device(device)
    if tc.loss not in ("ssi", "metric"):
        raise ValueError(f"student loss must be 'ssi' or 'metric', got {tc.loss!r}")
    if tc.read_far_weight and tc.loss != "metric":
        raise ValueError("read_far_weight needs the metric loss: a relative student has no true scale")
    from tqdm import tqdm

    # --- seeding
    torch.manual_seed(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)

    net = (net or StudentNet()).to(device)
    cfg = net.config
    net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    rgb_t = torch.from_numpy(rgb)
    tgt_t = torch.from_numpy(target.astype(np.float32))
    msk_t = torch.from_numpy(mask.astype(bool))
    n = rgb.shape[0]
    history: list[dict[str, float]] = []
    t0 = time.monotonic()
    bar = tqdm(total=tc.steps, desc="student", unit="step", disable=not progress, dynamic_ncols=True)
    ema = math.nan
    try:
        for step in range(tc.steps):
            # The schedule follows whichever runs out first, steps or the time budget: on a shared
            # machine the step rate varies a lot, and a run cut short must still end annealed.
            frac = step / tc.steps
            if tc.time_budget_s:
                frac = max(frac, (time.monotonic() - t0) / tc.time_budget_s)
            if frac >= 1.0:
                log.info("time budget of %.0f s spent after %d of %d steps", tc.time_budget_s, step, tc.steps)
                break
            lr = _lr_at(frac, tc.lr)
            for group in opt.param_groups:
                group["lr"] = lr
            idx = torch.from_numpy(rng.integers(0, n, tc.batch))
            x = rgb_t[idx].permute(0, 3, 1, 2).float() / 255.0
            y, m = tgt_t[idx], msk_t[idx]
            flip = torch.rand(tc.batch, generator=gen) < 0.5
            x[flip] = x[flip].flip(-1)
            y[flip] = y[flip].flip(-1)
            m[flip] = m[flip].flip(-1)
            x = augment(x, gen).to(device, non_blocking=True)
            y, m = y.to(device, non_blocking=True), m.to(device, non_blocking=True)
            mean = torch.tensor(cfg.mean, device=device).view(1, 3, 1, 1)
            std = torch.tensor(cfg.std, device=device).view(1, 3, 1, 1)
            pred = net((x - mean) / std)[:, 0]
            if pred.shape[-2:] != y.shape[-2:]:
                pred = F.interpolate(pred[:, None], size=y.shape[-2:], mode="bilinear", align_corners=False)[
                    :, 0
                ]
            if tc.loss == "metric":
                loss, parts = metric_loss(pred, y, m, tc.grad_weight, tc.metric_weight, tc.read_far_weight)
            else:
                loss, parts = ssi_loss(pred, y, m, tc.grad_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            rec = {
                "step": float(step),
                "loss": float(loss.detach()),
                **parts,
                "lr": lr,
            }
            history.append(rec)
            ema = rec["loss"] if math.isnan(ema) else 0.98 * ema + 0.02 * rec["loss"]
            bar.update(1)
            bar.set_postfix(loss=f"{ema:.4f}")
            if on_step is not None:
                on_step(step, rec)
    finally:
        bar.close()
    net.eval()
    return net.cpu(), history


def predict(
    net: StudentNet, rgb: np.ndarray, batch: int = 64, device: torch.device | str | None = None
) -> np.ndarray:
    """Raw student output (N, h, w) for uint8 RGB (N, H, W, 3) at the network's input size.

    Runs where ``net`` is, or on ``device`` (the network is moved there and stays).
    """
    net.eval()
    if device is not None:
        net.to(device)
    dev = next(net.parameters()).device
    outs = []
    with torch.inference_mode():
        for i in range(0, rgb.shape[0], batch):
            x = _to_input(torch.from_numpy(rgb[i : i + batch]).to(dev), net.config)
            outs.append(net(x)[:, 0].float().cpu().numpy())
    return np.concatenate(outs) if outs else np.zeros((0, 1, 1), np.float32)


def constant_prior(target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The baseline: the mean of the per-frame normalised training targets (one fixed map)."""
    t = torch.from_numpy(target.astype(np.float32))
    m = torch.from_numpy(mask.astype(bool))
    z = _normalise(t, m) * m.float()
    prior = (z.sum(0) / m.float().sum(0).clamp_min(1.0)).numpy()
    # Shift to positive (any affine map scores the same after alignment).
    return (prior - prior.min() + 1e-3).astype(np.float32)


def evaluate(preds: np.ndarray, depth: np.ndarray, align: bool = True) -> Score:
    """AbsRel and delta1 after per-frame scale-and-shift alignment in inverse depth; with
    ``align=False``, of metric inverse depth (1/m) as it is."""
    return score_many(list(preds), [d.astype(np.float32) for d in depth], align)


def span_min_for(preds: np.ndarray, depth: np.ndarray, metric_span_min: float) -> float:
    """The student's minimum span: the metric one (1/m) carried into the student's output units.

    Alignment gives ``1/d ~ s * p + t``; a span of ``metric_span_min`` in 1/m is a span of
    ``metric_span_min / s`` in output units (median ``s`` over frames).
    """
    from gcs.depth.metrics import score_frame

    scales = [score_frame(p, d.astype(np.float32)).scale for p, d in zip(preds, depth, strict=True)]
    good = [s for s in scales if np.isfinite(s) and s > 0]
    if not good:
        raise ValueError("cannot derive span_min: no frame aligned with a positive scale")
    return float(metric_span_min / np.median(good))
