"""``depth-anything``: Depth Anything V2 through transformers, offline, strictly loaded.

Accepted model paths (``--depth-model PATH`` or ``$MAVNAV_DEPTH_MODEL``):
- a Hugging Face model directory: ``config.json`` + ``model.safetensors`` (or ``pytorch_model.bin``),
  ``preprocessor_config.json`` optional (sizes and statistics are read from it when present);
- a bare ``.safetensors`` with Hugging Face names: ``config.json`` beside it is used, else
  V2-Small's architecture is assumed (the file must then match it exactly);
- the original repository's ``depth_anything_v2_vit*.pth`` (``pretrained.*``, ``depth_head.*``):
  mapped by :mod:`gcs.depth.da_keys` (fused qkv split); architecture from a ``config.json`` beside
  it or read off the tensor shapes.

Every path goes through ``from_pretrained`` (which also translates transformers' internal renames)
and any missing, unexpected or mismatched tensor fails loading: no silently random weights.
Preprocessing is done with OpenCV (no torchvision): keep aspect, short side ``input_size`` rounded
to multiples of 14, ImageNet mean/std. The output is relative inverse depth (near = large).
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gcs.depth.base import DepthModelError, DepthOutput, check_rgb
from gcs.depth.da_keys import infer_config_dict, original_to_hf, v2_small_config_dict
from gcs.depth.preprocess import HfPreprocessorConfig, multiple_size, to_tensor_array
from gcs.device import autocast_dtype, cpu_has_bf16

__all__ = ["DepthAnythingBackend", "cpu_has_bf16", "load_depth_anything", "random_model", "save_random_model"]

log = logging.getLogger(__name__)

#: Default minimum span of Depth Anything's raw output for the view normalisation. Not measured
#: here (no weights): V2-Small's relative disparity spans a few units on indoor frames, so this
#: keeps a flat wall from being stretched to the full range; override with ``span_min``.
DA_SPAN_MIN = 0.25
EXPECTED = [
    "a Hugging Face model directory (config.json + model.safetensors, preprocessor_config.json optional)",
    "a bare .safetensors (config.json beside it, else V2-Small assumed)",
    "the original depth_anything_v2_vits.pth",
]
HOW = "Name it with --depth-model PATH or $MAVNAV_DEPTH_MODEL (weights cannot be downloaded here)."


class StrictLoadError(ValueError):
    """A checkpoint whose tensors do not match the architecture exactly."""


def _read_state(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    # Some training scripts wrap the weights one level down.
    for wrap in ("model", "state_dict"):
        if isinstance(obj, dict) and wrap in obj and isinstance(obj[wrap], dict):
            obj = obj[wrap]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise StrictLoadError(f"{path}: not a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in obj.items()}


def _from_pretrained(directory: Path) -> Any:
    from transformers import DepthAnythingForDepthEstimation
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    try:
        loaded: Any = DepthAnythingForDepthEstimation.from_pretrained(
            str(directory), local_files_only=True, output_loading_info=True
        )
    except (RuntimeError, ValueError) as e:
        # transformers raises by itself on shape mismatches; same meaning as our checks below.
        raise StrictLoadError(f"checkpoint does not match the architecture: {str(e)[:500]}") from e
    model, info = loaded
    bad = {k: sorted(info.get(k) or []) for k in ("missing_keys", "unexpected_keys", "mismatched_keys")}
    errors = info.get("error_msgs") or []
    if any(bad.values()) or errors:
        detail = "; ".join(f"{k}: {len(v)} {v[:5]}" for k, v in bad.items() if v)
        raise StrictLoadError(
            f"checkpoint does not match the architecture ({detail}{'; ' if errors else ''}{errors})"
        )
    return model


def _load_from_state(state: dict[str, torch.Tensor], config: dict[str, Any]) -> Any:
    """Write a temporary HF directory so loading goes through ``from_pretrained``'s checks and renames."""
    from safetensors.torch import save_file

    with tempfile.TemporaryDirectory(prefix="mavnav-da-") as tmp:
        d = Path(tmp)
        save_file(
            {k: v.contiguous() for k, v in state.items()},
            str(d / "model.safetensors"),
            metadata={"format": "pt"},
        )
        (d / "config.json").write_text(json.dumps(config))
        return _from_pretrained(d)


def load_depth_anything(path: str | Path | None) -> tuple[Any, HfPreprocessorConfig]:
    """(model in eval mode, preprocessing) from any accepted path; raises on anything incomplete."""
    if path is None:
        raise DepthModelError("depth-anything", None, EXPECTED, HOW)
    p = Path(path).expanduser()
    if p.is_dir():
        have_weights = any((p / f).is_file() for f in ("model.safetensors", "pytorch_model.bin"))
        if not (p / "config.json").is_file() or not have_weights:
            raise DepthModelError(
                "depth-anything", p, ["config.json", "model.safetensors (or pytorch_model.bin)"], HOW
            )
        model = _from_pretrained(p)
        pre = HfPreprocessorConfig.read(p / "preprocessor_config.json")
    elif p.is_file() and p.suffix in (".safetensors", ".pth", ".pt", ".bin"):
        state = _read_state(p)
        beside = p.parent / "config.json"
        original = any(k.startswith("pretrained.") for k in state)
        if original:
            config = json.loads(beside.read_text()) if beside.is_file() else infer_config_dict(state)
            state = original_to_hf(state)
        elif beside.is_file():
            config = json.loads(beside.read_text())
        else:
            log.warning("no config.json beside %s: assuming Depth Anything V2 Small's architecture", p)
            config = v2_small_config_dict()
        model = _load_from_state(state, config)
        pre = HfPreprocessorConfig.read(p.parent / "preprocessor_config.json")
    else:
        raise DepthModelError("depth-anything", p, EXPECTED, HOW)
    model.eval()
    return model, pre


class DepthAnythingBackend:
    """Depth Anything V2 on ``device`` (the CPU or a CUDA GPU), returning relative inverse depth.

    ``bf16``: reduced-precision autocast, True (bf16), False (fp32) or None (auto: bf16 on a CPU
    with bf16 instructions, fp16 on CUDA; :func:`gcs.device.autocast_dtype`).
    """

    name = "depth-anything"
    kind: DepthOutput = "inverse"
    diagnosis_only = False

    def __init__(
        self,
        model_path: str | Path | None = None,
        input_size: int | None = None,
        bf16: bool | None = None,
        threads: int | None = None,
        span_min: float = DA_SPAN_MIN,
        device: torch.device | str = "cpu",
    ) -> None:
        t0 = time.perf_counter()
        if threads:
            torch.set_num_threads(int(threads))
        self.device = torch.device(device)
        model, self.pre = load_depth_anything(model_path)
        # Loaded on the CPU (strict checks), then moved: weights stay fp32, autocast casts per op.
        self.model = model.to(self.device)
        #: Input short side in pixels (a multiple of the patch size, 14).
        self.input_size = int(input_size or self.pre.short_side)
        if self.input_size <= 0 or self.input_size % self.pre.multiple:
            raise ValueError(
                f"input_size must be a positive multiple of {self.pre.multiple}, got {self.input_size}"
            )
        #: The autocast dtype (None: fp32).
        self.amp = autocast_dtype(self.device, bf16)
        self.bf16 = self.amp == torch.bfloat16
        self.span_min = float(span_min)
        log.info(
            "depth-anything loaded from %s in %.1f s (short side %d, %s, %s)",
            model_path,
            time.perf_counter() - t0,
            self.input_size,
            self.device,
            "fp32" if self.amp is None else f"{str(self.amp).removeprefix('torch.')} autocast",
        )

    def input_hw(self, h: int, w: int) -> tuple[int, int]:
        return multiple_size(h, w, self.input_size, self.pre.multiple)

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        check_rgb(rgb)
        h, w = self.input_hw(*rgb.shape[:2])
        x = torch.from_numpy(to_tensor_array(rgb, h, w, self.pre.mean, self.pre.std, self.pre.interpolation))
        x = x.to(self.device, non_blocking=True)
        amp = self.amp
        with (
            torch.inference_mode(),
            torch.autocast(self.device.type, dtype=amp or torch.bfloat16, enabled=amp is not None),
        ):
            out = self.model(pixel_values=x).predicted_depth
        # .cpu() waits for the GPU: the frame's time includes the compute, and errors surface here.
        return out[0].float().cpu().numpy()


def random_model(config: dict[str, Any], seed: int = 0) -> Any:
    """A randomly initialised Depth Anything of ``config`` (tests, benchmarks: same compute as trained)."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    torch.manual_seed(seed)
    cfg = DepthAnythingConfig(**{k: v for k, v in config.items() if k not in ("model_type", "architectures")})
    return DepthAnythingForDepthEstimation(cfg).eval()


def save_random_model(
    directory: Path, config: dict[str, Any], seed: int = 0, preprocessor: dict[str, Any] | None = None
) -> Any:
    """Write a random-init model as a Hugging Face directory (config.json, model.safetensors)."""
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    model = random_model(config, seed)
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(directory))
    if preprocessor is not None:
        (directory / "preprocessor_config.json").write_text(json.dumps(preprocessor))
    return model
