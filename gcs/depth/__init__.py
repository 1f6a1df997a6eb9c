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

:class:`DepthOptions` is the programs' common depth options and their flags (``--depth-model``,
``--depth-size``, ``--depth-bf16``, ``--depth-engine``; :func:`add_depth_args`);
``DepthOptions.build(name, device)`` makes the backend ``name`` (a program's ``--depth``) with
them, on the program's ``--device`` (:class:`gcs.device.DeviceOptions`).
"""

from __future__ import annotations

import argparse
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from gcs.depth.base import DepthBackend, DepthInputError, DepthModelError, DepthOutput, check_rgb
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "DepthBackend",
    "DepthInputError",
    "DepthModelError",
    "DepthName",
    "DepthOptions",
    "DepthOutput",
    "add_depth_args",
    "check_rgb",
    "make_backend",
]

#: A depth backend's name (a program's ``--depth``).
DepthName = Literal["student", "depth-anything", "onnx", "sim-truth"]
BACKENDS: tuple[str, ...] = typing.get_args(DepthName)
#: The flags of :class:`DepthOptions` are its fields under this prefix (``--depth-model``).
PREFIX = "depth_"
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


@dataclass(frozen=True)
class DepthOptions:
    """The depth backend's options shared by ``gcs fly`` and ``gcs eval``: a config that is its CLI.

    Flags under the prefix ``depth_`` (:data:`PREFIX`): field ``model`` is ``--depth-model``. The
    backend's name (``--depth``) is each program's own field, for its default differs (``gcs fly``:
    ``student``; ``gcs eval``: ``sim-truth``).
    """

    #: Model file or directory of the depth backend.
    model: Path | None = field(
        default=None,
        metadata={
            "help_default": "$MAVNAV_STUDENT_MODEL, $MAVNAV_DEPTH_MODEL or $MAVNAV_DEPTH_ONNX by "
            "backend, else the shipped student"
        },
    )
    #: depth-anything/onnx input short side (px), a multiple of 14.
    size: int | None = field(default=None, metadata={"metavar": "PX", "help_default": "the model's own"})
    #: Reduced precision for depth-anything: on = bf16 autocast, off = fp32, auto = bf16 where the
    #: CPU supports it, fp16 autocast on CUDA.
    bf16: Literal["auto", "on", "off"] = "auto"
    #: How the student runs (onnxruntime is faster and steadier on a busy CPU).
    engine: Literal["torch", "onnxruntime"] = "torch"

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> DepthOptions:
        return dataclass_from_args(cls, args, prefix=PREFIX)

    def check(self, backend: str) -> None:
        """Refuse (ValueError) a ``--depth-model`` the chosen backend would never read.

        ``--depth sim-truth`` (``gcs eval``'s default) uses the simulator's depth: a model named
        beside it would be silently ignored, and a missing one would not even be noticed.
        """
        if self.model is not None and backend == "sim-truth":
            state = "" if self.model.exists() else " (no such file either)"
            raise ValueError(
                f"--depth-model {self.model}{state}: --depth sim-truth reads no model file; name the "
                "backend that reads it (--depth student: a .safetensors, --depth onnx: a .onnx, "
                "--depth depth-anything: a model directory)"
            )

    def build(self, backend: str, device: Any = None, metric: bool = False, **extra: Any) -> DepthBackend:
        """:func:`make_backend` ``backend`` with these options, on ``device`` (a torch device or
        its string; None: the CPU).

        ``metric``: metric depth is needed (view contract version 2, or the pilot's reflex). Then
        ``student`` with no model named (no ``--depth-model``, no ``$MAVNAV_STUDENT_MODEL``) is
        the shipped *metric* student, not the shipped relative one, which could not make the view.
        """
        opts: dict[str, Any] = dict(extra)
        model = self.model
        if metric and backend == "student" and model is None and not os.environ.get(ENV_VARS["student"]):
            import logging

            from gcs.assets import shipped_metric_student

            model = shipped_metric_student()
            logging.getLogger(__name__).info(
                "metric depth needed (a version-2 view, or the reflex): the shipped metric student %s", model
            )
        if backend in ("depth-anything", "onnx") and self.size:
            opts["input_size"] = self.size
        if backend == "depth-anything":
            opts["bf16"] = {"auto": None, "on": True, "off": False}[self.bf16]
        if backend == "student" and self.engine != "torch":
            opts["engine"] = self.engine
        if backend != "sim-truth" and device is not None:
            from gcs.device import resolve_device

            opts["device"] = resolve_device(str(device))
        return make_backend(backend, model, **opts)


def add_depth_args(parser: argparse.ArgumentParser) -> None:
    """The :class:`DepthOptions` flags, in a group ``depth`` of ``parser``."""
    add_dataclass_args(parser.add_argument_group("depth"), DepthOptions, prefix=PREFIX)
