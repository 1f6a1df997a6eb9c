"""Distillation: a teacher backend's relative depth on recorded frames becomes the student's target.

A user with Depth Anything weights records flights in their own building (``gcs record``), then
distils the teacher into the student (``gcs depth-distill``) for a CPU-real-time estimator that
knows their building. The loss is the same scale-and-shift-invariant one as in simulator training,
so the teacher's arbitrary per-frame scale and shift do not matter.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from gcs.depth.base import DepthBackend
from gcs.depth.student import StudentNet
from gcs.depth.train import ssi_loss
from gcs.recording import read_recording
from shared.camera import decode_jpeg
from shared.keys import Keyspace
from shared.messages import MessageError

log = logging.getLogger(__name__)


def camera_frames(files: Iterable[Path], every: int = 1, max_frames: int | None = None) -> list[np.ndarray]:
    """RGB frames of every recorded ``.../camera`` message (every ``every``-th), bad ones skipped."""
    frames: list[np.ndarray] = []
    bad = 0
    for path in files:
        n = 0
        for r in read_recording(path):
            ks = Keyspace.of(r.key)
            if ks is None or r.key != ks.camera():
                continue
            n += 1
            if (n - 1) % every:
                continue
            try:
                frames.append(decode_jpeg(r.payload))
            except MessageError:
                bad += 1
                continue
            if max_frames is not None and len(frames) >= max_frames:
                return frames
    if bad:
        log.warning("skipped %d undecodable camera frames", bad)
    return frames


@dataclass
class DistillSet:
    """Student inputs (N, h, w, 3) uint8 and teacher targets (N, h/2, w/2) float32."""

    rgb: np.ndarray
    target: np.ndarray

    def __len__(self) -> int:
        return int(self.rgb.shape[0])


def teacher_targets(
    teacher: DepthBackend, frames: list[np.ndarray], in_hw: tuple[int, int], progress: bool = True
) -> DistillSet:
    """Run the teacher on each frame; squash frames and targets to the student's sizes."""
    from tqdm import tqdm

    if teacher.kind != "inverse":
        raise ValueError(
            f"teacher {teacher.name} outputs {teacher.kind} depth; distillation wants inverse depth"
        )
    h, w = in_hw
    rgb = np.empty((len(frames), h, w, 3), np.uint8)
    tgt = np.empty((len(frames), h // 2, w // 2), np.float32)
    for i, f in enumerate(tqdm(frames, desc=f"teacher {teacher.name}", unit="frame", disable=not progress)):
        rgb[i] = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
        t = teacher.estimate(f).astype(np.float32)
        interp = cv2.INTER_AREA if t.shape[0] >= h // 2 else cv2.INTER_LINEAR
        tgt[i] = cv2.resize(t, (w // 2, h // 2), interpolation=interp)
    return DistillSet(rgb, tgt)


def distill_loss(net: StudentNet, ds: DistillSet, batch: int = 64) -> float:
    """Mean scale-and-shift-invariant loss of ``net`` against the teacher's targets."""
    from gcs.depth.train import predict

    pred = torch.from_numpy(predict(net, ds.rgb, batch))
    tgt = torch.from_numpy(ds.target)
    if pred.shape[-2:] != tgt.shape[-2:]:
        pred = torch.nn.functional.interpolate(pred[:, None], size=tgt.shape[-2:], mode="bilinear")[:, 0]
    loss, _ = ssi_loss(pred, tgt, torch.ones_like(tgt, dtype=torch.bool))
    return float(loss)


def span_min_from_teacher(net: StudentNet, ds: DistillSet, teacher_span_min: float) -> float:
    """The teacher's minimum span carried into the student's units (median alignment scale)."""
    from gcs.depth.metrics import align_scale_shift
    from gcs.depth.train import predict

    preds = predict(net, ds.rgb)
    scales = []
    for p, t in zip(preds, ds.target, strict=True):
        if p.shape != t.shape:
            p = cv2.resize(p, (t.shape[1], t.shape[0]), interpolation=cv2.INTER_LINEAR)
        s, _ = align_scale_shift(p, t)
        if np.isfinite(s) and s > 0:
            scales.append(s)
    if not scales:
        raise ValueError("the student does not correlate positively with the teacher on any frame")
    return float(teacher_span_min / np.median(scales))
