"""Frame preprocessing with OpenCV (no torchvision: it does not import beside the CPU torch here)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_INTERP = {
    "bicubic": cv2.INTER_CUBIC,
    "bilinear": cv2.INTER_LINEAR,
    "area": cv2.INTER_AREA,
    "nearest": cv2.INTER_NEAREST,
}
# PIL resample codes as written in Hugging Face preprocessor_config.json.
_PIL_RESAMPLE = {0: "nearest", 2: "bilinear", 3: "bicubic", 1: "area", 4: "area", 5: "bicubic"}


def multiple_size(h: int, w: int, short_side: int, multiple: int = 14) -> tuple[int, int]:
    """(h', w') with the short side ``short_side`` and both sides multiples of ``multiple`` (aspect kept)."""
    if short_side <= 0 or short_side % multiple:
        raise ValueError(f"input short side must be a positive multiple of {multiple}, got {short_side}")
    scale = short_side / min(h, w)

    def fit(x: int) -> int:
        return max(multiple, round(x * scale / multiple) * multiple)

    return fit(h), fit(w)


@dataclass(frozen=True)
class Preprocess:
    """Resize to (height, width), scale to [0, 1], subtract mean, divide by std, NCHW float32."""

    height: int
    width: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    interpolation: str = "bicubic"

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        return to_tensor_array(rgb, self.height, self.width, self.mean, self.std, self.interpolation)


def to_tensor_array(
    rgb: np.ndarray,
    height: int,
    width: int,
    mean: tuple[float, ...] = IMAGENET_MEAN,
    std: tuple[float, ...] = IMAGENET_STD,
    interpolation: str = "bicubic",
) -> np.ndarray:
    """(1, 3, height, width) float32 from an RGB uint8 image."""
    h, w = rgb.shape[:2]
    interp = _INTERP[interpolation]
    # Area averaging is the right filter when shrinking a lot (and the fastest); keep the
    # configured one when enlarging or for models trained with it at similar scale.
    if interpolation != "nearest" and (h >= 2 * height and w >= 2 * width):
        interp = cv2.INTER_AREA
    img = rgb if (h, w) == (height, width) else cv2.resize(rgb, (width, height), interpolation=interp)
    x = img.astype(np.float32)
    scale = np.asarray(std, dtype=np.float32) * 255.0
    x = (x - np.asarray(mean, dtype=np.float32) * 255.0) / scale
    return np.ascontiguousarray(x.transpose(2, 0, 1))[None]


@dataclass(frozen=True)
class HfPreprocessorConfig:
    """What we read from a Hugging Face ``preprocessor_config.json`` (defaults: Depth Anything's)."""

    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    short_side: int = 518
    multiple: int = 14
    interpolation: str = "bicubic"

    @classmethod
    def read(cls, path: Path | None) -> HfPreprocessorConfig:
        if path is None or not path.is_file():
            return cls()
        data = json.loads(path.read_text())
        size = data.get("size") or {}
        short = (
            int(size.get("shortest_edge") or size.get("height") or cls.short_side)
            if isinstance(size, dict)
            else int(size)
        )
        mean = tuple(float(v) for v in data.get("image_mean", IMAGENET_MEAN))
        std = tuple(float(v) for v in data.get("image_std", IMAGENET_STD))
        if len(mean) != 3 or len(std) != 3:
            raise ValueError(f"{path}: image_mean/image_std must have 3 values")
        return cls(
            mean=(mean[0], mean[1], mean[2]),
            std=(std[0], std[1], std[2]),
            short_side=short,
            multiple=int(data.get("ensure_multiple_of", cls.multiple) or 1),
            interpolation=_PIL_RESAMPLE.get(int(data.get("resample", 3)), "bicubic"),
        )
