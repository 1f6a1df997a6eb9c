"""``onnx``: a depth network exported to ONNX, run by onnxruntime (CUDA provider or CPU).

On ``device="cuda[:N]"`` the session uses onnxruntime's ``CUDAExecutionProvider`` when the
installed build has it (``onnxruntime-gpu``), else the CPU provider, and says which in the log
(:func:`gcs.device.onnx_providers`).

Files written by ``python -m gcs depth-export`` carry their preprocessing, output kind and span in
the model's metadata (``mavnav_depth``: JSON). Other exports (e.g. a Depth Anything ONNX from
the web) get Depth Anything's preprocessing: ImageNet statistics and either the model's fixed
input shape or ``input_size`` on the short side (multiples of 14) for a dynamic one. The input
name is read from the session (``pixel_values``, ``image``, ...), never assumed.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from gcs.depth.base import DepthModelError, DepthOutput, check_rgb
from gcs.depth.preprocess import IMAGENET_MEAN, IMAGENET_STD, multiple_size, to_tensor_array

log = logging.getLogger(__name__)

META_KEY = "mavnav_depth"
#: Span for third-party exports (assumed Depth Anything-like raw output), as for depth-anything.
DEFAULT_SPAN_MIN = 0.25


class OnnxBackend:
    """Any ONNX depth model with one image input (N, 3, H, W) and one depth output."""

    name = "onnx"
    diagnosis_only = False

    def __init__(
        self,
        model_path: str | Path | None = None,
        input_size: int | None = None,
        threads: int | None = None,
        span_min: float | None = None,
        kind: DepthOutput | None = None,
        device: Any = "cpu",
    ) -> None:
        import onnxruntime as ort

        from gcs.device import onnx_providers, provider_note

        how = (
            "Export one (`python -m gcs depth-export`) and name it with --depth-model or $MAVNAV_DEPTH_ONNX."
        )
        if model_path is None or not Path(model_path).is_file():
            raise DepthModelError(
                "onnx", model_path, ["an .onnx file with one image input (N, 3, H, W)"], how
            )
        self.path = Path(model_path)
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads or os.environ.get("OMP_NUM_THREADS") or 0)
        so.log_severity_level = 3
        available = ort.get_available_providers()
        providers = onnx_providers(available, device)
        try:
            self.session = ort.InferenceSession(str(self.path), so, providers=providers)
        except Exception as e:  # onnxruntime raises its own untyped errors for bad files
            raise DepthModelError(
                "onnx", self.path, ["a valid ONNX model"], f"{how} (onnxruntime: {e})"
            ) from e
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise ValueError(
                f"{self.path}: expected one (N, 3, H, W) input, got {[(i.name, i.shape) for i in inputs]}"
            )
        self.input_name = inputs[0].name
        self.output_name = self.session.get_outputs()[0].name
        meta: dict[str, Any] = {}
        custom = self.session.get_modelmeta().custom_metadata_map
        if META_KEY in custom:
            meta = json.loads(custom[META_KEY])
        self.meta = meta
        self.kind: DepthOutput = kind or meta.get("kind", "inverse")
        self.span_min = float(span_min if span_min is not None else meta.get("span_min", DEFAULT_SPAN_MIN))
        self.mean = tuple(meta.get("mean", IMAGENET_MEAN))
        self.std = tuple(meta.get("std", IMAGENET_STD))
        self.interpolation = str(meta.get("interpolation", "bicubic"))
        shape = inputs[0].shape
        fixed = isinstance(shape[2], int) and isinstance(shape[3], int)
        self.fixed_hw: tuple[int, int] | None = (int(shape[2]), int(shape[3])) if fixed else None
        self.input_size = int(input_size or meta.get("short_side", 518))
        self.multiple = int(meta.get("multiple", 14))
        #: The providers the session really uses (onnxruntime drops those it cannot start).
        self.providers = list(self.session.get_providers())
        log.info(
            "onnx depth %s: input %r %s, kind %s; %s",
            self.path,
            self.input_name,
            shape,
            self.kind,
            provider_note(available, device, self.providers),
        )

    def input_hw(self, h: int, w: int) -> tuple[int, int]:
        if self.fixed_hw is not None:
            return self.fixed_hw
        return multiple_size(h, w, self.input_size, self.multiple)

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        check_rgb(rgb)
        h, w = self.input_hw(*rgb.shape[:2])
        x = to_tensor_array(rgb, h, w, self.mean, self.std, self.interpolation)
        (y,) = self.session.run([self.output_name], {self.input_name: x})
        y = np.asarray(y, dtype=np.float32)
        # Exports differ: (N, H, W) or (N, 1, H, W).
        while y.ndim > 2:
            y = y[0]
        return y
