"""ONNX export of the student or Depth Anything, with preprocessing recorded in the file's metadata."""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path
from typing import Any

import torch

from gcs.depth.onnx_backend import META_KEY

log = logging.getLogger(__name__)


class _DepthOnly(torch.nn.Module):
    """Depth Anything's forward returning the bare depth tensor (ONNX wants plain outputs)."""

    def __init__(self, model: Any) -> None:
        super().__init__()
        self.model = model

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixel_values).predicted_depth


class _Metres(torch.nn.Module):
    """A metric student's 1/m output as metres, so the file's ``kind`` is plainly ``metric``."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        from shared.view import MIN_INVERSE

        return 1.0 / self.net(image).clamp_min(MIN_INVERSE)


def export_onnx(
    backend: str,
    model_path: str | Path | None,
    out: Path,
    input_size: int | None = None,
    aspect: tuple[int, int] = (4, 3),
    opset: int = 17,
) -> dict[str, Any]:
    """Write ``out`` (.onnx) for ``student`` or ``depth-anything``; returns the metadata written.

    The input shape is fixed (the student's own; Depth Anything's from ``input_size`` on the short
    side of a ``aspect`` (w, h) frame): fixed shapes export cleanly and run fastest in onnxruntime.
    """
    import onnx

    meta: dict[str, Any]
    if backend == "student":
        from gcs.depth.student import StudentBackend

        sb = StudentBackend(model_path)
        net: torch.nn.Module = sb.net if sb.kind == "inverse" else _Metres(sb.net)
        h, w = sb.meta.config.input_hw
        meta = {
            "source": "student",
            "kind": sb.kind,
            "span_min": sb.span_min,
            "mean": list(sb.meta.config.mean),
            "std": list(sb.meta.config.std),
            "interpolation": "area",
        }
        input_name, output_name = "image", "inverse_depth" if sb.kind == "inverse" else "depth_m"
    elif backend == "depth-anything":
        from gcs.depth.anything import DepthAnythingBackend
        from gcs.depth.preprocess import multiple_size

        da = DepthAnythingBackend(model_path, input_size=input_size, bf16=False)
        net = _DepthOnly(da.model)
        h, w = multiple_size(aspect[1] * 100, aspect[0] * 100, da.input_size, da.pre.multiple)
        meta = {
            "source": "depth-anything",
            "kind": "inverse",
            "span_min": da.span_min,
            "mean": list(da.pre.mean),
            "std": list(da.pre.std),
            "interpolation": da.pre.interpolation,
            "short_side": da.input_size,
            "multiple": da.pre.multiple,
        }
        input_name, output_name = "pixel_values", "predicted_depth"
    else:
        raise ValueError(f"cannot export depth backend {backend!r} (student or depth-anything)")
    meta["input_hw"] = [h, w]
    out.parent.mkdir(parents=True, exist_ok=True)
    net.eval()
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of one that needs onnxscript (not installed).
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (torch.zeros(1, 3, h, w),),
            str(out),
            input_names=[input_name],
            output_names=[output_name],
            opset_version=opset,
            dynamo=False,
        )
    model = onnx.load(str(out))
    prop = model.metadata_props.add()
    prop.key, prop.value = META_KEY, json.dumps(meta)
    onnx.save(model, str(out))
    log.info("wrote %s (%s, input %dx%d)", out, backend, w, h)
    return meta
