"""``python -m gcs depth-export``: write a depth backend (student or Depth Anything) as ONNX.

The export itself runs on the CPU (an ONNX file does not depend on a device); ``--device`` is
where ``--check`` runs the torch reference and the exported file (onnxruntime's CUDA provider
when it has one).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from gcs.device import add_device_arg

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--depth", default="student", choices=["student", "depth-anything"], help="what to export"
    )
    parser.add_argument(
        "--depth-model", metavar="PATH", help="model file or directory (default: the shipped student)"
    )
    parser.add_argument("--out", required=True, type=Path, metavar="FILE", help="the .onnx file to write")
    parser.add_argument(
        "--depth-size", type=int, metavar="PX", help="depth-anything input short side (multiple of 14)"
    )
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (default: 17)")
    parser.add_argument(
        "--check", action="store_true", help="run the export once through onnxruntime and compare"
    )
    add_device_arg(parser)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from gcs.depth import DepthModelError, make_backend
    from gcs.depth.export import export_onnx
    from gcs.device import DeviceError, device_from_args

    try:
        device = device_from_args(args, "the check")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    try:
        meta = export_onnx(
            args.depth, args.depth_model, args.out, input_size=args.depth_size, opset=args.opset
        )
    except DepthModelError as e:
        log.error("%s", e)
        return 2
    log.info("exported %s -> %s (input %s)", args.depth, args.out, meta["input_hw"])
    if args.check:
        rng = np.random.default_rng(0)
        rgb = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
        ref = make_backend(
            args.depth,
            args.depth_model,
            device=device,
            **({"bf16": False} if args.depth != "student" else {}),
        )
        got = make_backend("onnx", args.out, device=device)
        a, b = ref.estimate(rgb), got.estimate(rgb)
        if a.shape != b.shape:
            log.error("onnx output %s differs in shape from %s", b.shape, a.shape)
            return 1
        err = float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-9))
        log.info("onnx vs torch: max relative difference %.2e", err)
        if err > 1e-3:
            log.error("onnx output differs from torch by %.2e", err)
            return 1
    return 0
