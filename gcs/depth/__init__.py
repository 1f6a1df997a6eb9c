"""Monocular depth at the GCS: one interface, several backends, all ending in the view contract.

Use::

    from gcs.depth import make_backend
    from shared.view import depth_to_view

    depth = make_backend("student")                  # or "depth-anything", "onnx", "sim-truth"
    raw = depth.estimate(rgb)                        # rgb: uint8 (H, W, 3); raw: float32 (h, w)
    view = depth_to_view(raw, depth.kind, depth.span_min)   # float32 128x128 in [0, 1]

Backends (``make_backend(name, model_path=None, **opts)``; a missing or incomplete model file
raises :class:`DepthModelError` at construction, naming the path and the files expected):

- ``student`` (default): the project's small CNN, RGB -> relative inverse depth, trained on the
  simulator (``python -m gcs depth-train``) or distilled from a teacher on recorded frames
  (``python -m gcs depth-distill``). Default weights ``models/student/student.safetensors``;
  ``model_path`` or ``$MAVNAV_STUDENT_MODEL`` picks another file. Options: ``threads`` (torch's,
  process-wide; use 1 on a busy 2-core machine, where 2 threads measured ~10x slower) and
  ``engine`` (``"torch"``, or ``"onnxruntime"``: ~1 s more at start, faster and steadier per frame).
  It knows only the simulator unless distilled: real flight wants Depth Anything or a distilled student.
- ``depth-anything``: Depth Anything V2 through transformers, offline, from a Hugging Face model
  directory (``config.json`` + ``model.safetensors``), a bare ``.safetensors`` (+ ``config.json``
  beside it, or V2-Small's config assumed), or the original ``depth_anything_v2_vits.pth``;
  ``model_path`` or ``$MAVNAV_DEPTH_MODEL``. Loading is strict (missing or unexpected tensors fail).
  Options: ``input_size`` (short side, a multiple of 14; default: the model's
  ``preprocessor_config.json``, 518 for V2, about 1.5-2 s a frame on a 2-core CPU: fly with 252 or
  126, or on a GPU), ``bf16`` (True/False/None = auto: on a CPU, bf16 where it has AMX/AVX512-BF16,
  1.6-3x faster here; on CUDA, fp16), ``threads``, ``span_min``.
- ``onnx``: an ONNX export (``python -m gcs depth-export``, or a third-party Depth Anything export)
  through onnxruntime; ``model_path`` or ``$MAVNAV_DEPTH_ONNX``. Preprocessing comes from the
  file's metadata when it was written by depth-export; otherwise Depth Anything's (ImageNet
  statistics, ``input_size`` short side, or the model's fixed input shape).
- ``sim-truth``: the simulator's own metric depth, **diagnosis and comparison only** (``diagnosis_only``
  is True; never fly a real vehicle with it). The GCS cannot render, so the pilot feeds it: run
  the simulator with ``python -m sim --publish-depth``, which publishes metric depth on
  ``Keyspace.truth_depth()``; then either ``backend.attach(session, keys.truth_depth())`` (it
  subscribes and decodes by itself), or decode each sample with
  :func:`gcs.depth.sim_truth.decode_truth_depth` and call ``backend.set_truth(depth_m, seq)``.
  Then ``backend.estimate(rgb)`` returns the newest truth (``kind == "metric"``; ``backend.seq`` is
  the camera ``seq`` it belongs to) and raises :class:`~gcs.depth.sim_truth.TruthUnavailableError`
  before the first one (or when older than ``max_age_s``).

Every backend but ``sim-truth`` takes ``device`` (a ``torch.device`` or ``"cpu"``, ``"cuda:0"``;
default the CPU): the torch backends run there, onnxruntime picks its CUDA provider for a CUDA
device when it has one (:mod:`gcs.device`).

``add_depth_args(parser)`` gives the common flags (``--depth``, ``--depth-model``, ``--depth-size``,
``--depth-bf16``, ``--depth-engine``) and ``backend_from_args(args)`` builds from them, on the
device of ``args.device`` (``--device``, :func:`gcs.device.add_device_arg`) when it has one.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from gcs.depth.base import DepthBackend, DepthInputError, DepthModelError, DepthOutput, check_rgb

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "DepthBackend",
    "DepthInputError",
    "DepthModelError",
    "DepthOutput",
    "add_depth_args",
    "backend_from_args",
    "check_rgb",
    "make_backend",
]

BACKENDS: tuple[str, ...] = ("student", "depth-anything", "onnx", "sim-truth")
DEFAULT_BACKEND = "student"
#: Environment variables naming model files when no path is given.
ENV_VARS = {
    "student": "MAVNAV_STUDENT_MODEL",
    "depth-anything": "MAVNAV_DEPTH_MODEL",
    "onnx": "MAVNAV_DEPTH_ONNX",
}


def make_backend(
    name: str = DEFAULT_BACKEND, model_path: str | Path | None = None, **opts: Any
) -> DepthBackend:
    """Build a depth backend by name (see the module docstring for names, paths and options)."""
    if name not in BACKENDS:
        raise ValueError(f"unknown depth backend {name!r}; expected one of {', '.join(BACKENDS)}")
    if model_path is None and name in ENV_VARS:
        model_path = os.environ.get(ENV_VARS[name]) or None
    if name == "sim-truth":
        from gcs.depth.sim_truth import SimTruthBackend

        return SimTruthBackend(**opts)
    if name == "student":
        from gcs.depth.student import StudentBackend

        return StudentBackend(model_path, **opts)
    if name == "depth-anything":
        from gcs.depth.anything import DepthAnythingBackend

        return DepthAnythingBackend(model_path, **opts)
    from gcs.depth.onnx_backend import OnnxBackend

    return OnnxBackend(model_path, **opts)


def add_depth_args(parser: argparse.ArgumentParser, default: str = DEFAULT_BACKEND) -> None:
    """The depth flags shared by ``gcs fly``, ``gcs eval`` and the depth tools (``default``: the backend)."""
    g = parser.add_argument_group("depth")
    g.add_argument(
        "--depth",
        default=default,
        choices=BACKENDS,
        help=f"depth backend (default: {default})",
    )
    g.add_argument(
        "--depth-model",
        metavar="PATH",
        help="model file or directory (default: $MAVNAV_STUDENT_MODEL, $MAVNAV_DEPTH_MODEL or "
        "$MAVNAV_DEPTH_ONNX by backend, else the shipped student)",
    )
    g.add_argument(
        "--depth-size", type=int, metavar="PX", help="depth-anything/onnx input short side, a multiple of 14"
    )
    g.add_argument(
        "--depth-bf16",
        choices=["auto", "on", "off"],
        default="auto",
        help="reduced precision for depth-anything: on = bf16 autocast, off = fp32 (default: auto: "
        "bf16 where the CPU supports it, fp16 autocast on CUDA)",
    )
    g.add_argument(
        "--depth-engine",
        choices=["torch", "onnxruntime"],
        default="torch",
        help="how the student runs (default: torch; onnxruntime is faster and steadier on a busy CPU)",
    )


def check_depth_args(args: argparse.Namespace) -> None:
    """Refuse (ValueError) a ``--depth-model`` the chosen backend would never read.

    ``--depth sim-truth`` (``gcs eval``'s default) uses the simulator's depth: a model named beside
    it would be silently ignored, and a missing one would not even be noticed.
    """
    model = getattr(args, "depth_model", None)
    if model and args.depth == "sim-truth":
        from pathlib import Path

        state = "" if Path(model).exists() else " (no such file either)"
        raise ValueError(
            f"--depth-model {model}{state}: --depth sim-truth reads no model file; name the backend "
            "that reads it (--depth student: a .safetensors, --depth onnx: a .onnx, "
            "--depth depth-anything: a model directory)"
        )


def backend_from_args(args: argparse.Namespace, **extra: Any) -> DepthBackend:
    """:func:`make_backend` from the flags of :func:`add_depth_args`."""
    opts: dict[str, Any] = dict(extra)
    if args.depth in ("depth-anything", "onnx") and getattr(args, "depth_size", None):
        opts["input_size"] = args.depth_size
    if args.depth == "depth-anything":
        opts["bf16"] = {"auto": None, "on": True, "off": False}[getattr(args, "depth_bf16", "auto")]
    if args.depth == "student" and getattr(args, "depth_engine", "torch") != "torch":
        opts["engine"] = args.depth_engine
    if args.depth != "sim-truth" and getattr(args, "device", None):
        from gcs.device import resolve_device

        opts["device"] = resolve_device(args.device)
    return make_backend(args.depth, getattr(args, "depth_model", None), **opts)
