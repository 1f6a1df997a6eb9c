"""``python -m gcs depth-distill --teacher depth-anything --depth-model PATH FILE...``.

Trains the student from a teacher depth backend on the camera frames of recordings (MCAP files
from ``gcs record``): the teacher's relative inverse depth is the target, the loss is the same
scale-and-shift-invariant one as ``depth-train``. Starts from the shipped student by default.
Reports the held-out distillation loss before and after, and writes the new student file.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from pathlib import Path

from gcs.assets import shipped_student
from gcs.device import add_device_arg

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "files", nargs="+", type=Path, metavar="FILE", help="MCAP recordings with camera frames"
    )
    parser.add_argument("--teacher", default="depth-anything", choices=["depth-anything", "onnx", "student"])
    parser.add_argument(
        "--depth-model", metavar="PATH", help="the teacher's model (default: $MAVNAV_DEPTH_MODEL ...)"
    )
    parser.add_argument(
        "--depth-size", type=int, metavar="PX", help="teacher input short side (multiple of 14)"
    )
    parser.add_argument(
        "--init",
        default="shipped",
        help="student to start from: 'shipped', 'scratch' or a .safetensors path (default: shipped)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=shipped_student().with_name("distilled.safetensors"),
        help="student file to write (default: models/student/distilled.safetensors)",
    )
    parser.add_argument("--steps", type=int, default=2000, help="optimiser steps (default: 2000)")
    parser.add_argument("--batch", type=int, default=32, help="frames per step (default: 32)")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default: 1e-3)")
    parser.add_argument("--every", type=int, default=1, help="use every N-th camera frame (default: 1)")
    parser.add_argument("--max-frames", type=int, help="at most this many frames")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="frames held out for the loss report")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default: 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", type=Path, help="write a JSON report here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_device_arg(parser)


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np
    import torch

    from gcs.depth import DepthModelError, make_backend
    from gcs.depth.distill import (
        DistillSet,
        camera_frames,
        distill_loss,
        span_min_from_teacher,
        teacher_targets,
    )
    from gcs.depth.student import StudentMeta, StudentNet, load_student, save_student
    from gcs.depth.train import TrainConfig, train_student
    from gcs.device import DeviceError, device_from_args

    torch.set_num_threads(args.threads)
    try:
        device = device_from_args(args, "teacher and student")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    t0 = time.monotonic()
    missing = [str(f) for f in args.files if not f.is_file()]
    if missing:
        log.error("no such recording: %s", ", ".join(missing))
        return 2
    opts: dict[str, object] = {}
    if args.depth_size and args.teacher != "student":
        opts["input_size"] = args.depth_size
    try:
        teacher = make_backend(args.teacher, args.depth_model, device=device, **opts)
        if args.init == "scratch":
            net = StudentNet()
        else:
            net, _ = load_student(None if args.init == "shipped" else args.init)
    except DepthModelError as e:
        log.error("%s", e)
        return 2
    frames = camera_frames(args.files, args.every, args.max_frames)
    if len(frames) < 2:
        log.error(
            "found %d camera frames in %s: need at least 2", len(frames), ", ".join(map(str, args.files))
        )
        return 2
    ds = teacher_targets(teacher, frames, net.config.input_hw, progress=not args.no_progress)
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(ds))
    n_val = max(1, round(len(ds) * args.val_fraction))
    val = DistillSet(ds.rgb[order[:n_val]], ds.target[order[:n_val]])
    tr = DistillSet(ds.rgb[order[n_val:]], ds.target[order[n_val:]])
    before, train_before = distill_loss(net, val), distill_loss(net, tr)
    t_data = time.monotonic()
    tc = TrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed)
    mask = np.ones(tr.target.shape, bool)
    net, history = train_student(
        tr.rgb, tr.target, mask, tc, net, progress=not args.no_progress, device=device
    )
    after, train_after = distill_loss(net, val), distill_loss(net, tr)
    span_min = span_min_from_teacher(net, tr, teacher.span_min)
    command = "python -m gcs depth-distill " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    provenance = {
        "trained_on": f"distilled from {teacher.name} on {len(ds)} recorded frames",
        "teacher": teacher.name,
        "teacher_model": str(args.depth_model or ""),
        "recordings": [str(f) for f in args.files],
        "command": command,
        "val_loss_before": before,
        "val_loss_after": after,
        "train_loss_before": train_before,
        "train_loss_after": train_after,
    }
    save_student(args.out, net, StudentMeta(net.config, span_min, provenance))
    report = {
        **provenance,
        "frames": len(ds),
        "val_frames": n_val,
        "steps": len(history),
        "train_loss_first_last": [history[0]["loss"], float(np.mean([h["loss"] for h in history[-20:]]))],
        "span_min": span_min,
        "wall_s": {"teacher": t_data - t0, "train": time.monotonic() - t_data},
        "out": str(args.out),
    }
    if args.report:
        args.report.write_text(json.dumps(report, indent=2) + "\n")
    log.info(
        "distilled %s into %s: held-out loss %.4f -> %.4f (%d frames)",
        teacher.name,
        args.out,
        before,
        after,
        len(ds),
    )
    return 0
