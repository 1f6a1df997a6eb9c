"""The depth-estimator interface every backend implements, and the errors they raise."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Literal, Protocol, get_args, runtime_checkable

import numpy as np

DepthOutput = Literal["inverse", "metric"]
#: Every ``DepthOutput``, for the checks of files and arguments that name one.
DEPTH_OUTPUTS: tuple[str, ...] = get_args(DepthOutput)


@runtime_checkable
class DepthBackend(Protocol):
    """RGB frame -> a 2-D depth map that :func:`shared.view.depth_to_view` turns into the policy view.

    ``kind`` says what ``estimate`` returns: ``"inverse"`` (relative inverse depth, near = large,
    arbitrary scale and shift per frame: Depth Anything, the student) or ``"metric"`` (metres:
    the simulator's truth). ``span_min`` is this source's minimum span for the view normalisation
    (in its own units: 1/m for metric, raw output units for inverse). ``diagnosis_only`` is True
    for a backend that must never fly a real vehicle (``sim-truth``).
    """

    name: str
    kind: DepthOutput
    span_min: float
    diagnosis_only: bool

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        """Depth of one RGB uint8 frame (H, W, 3): float32 (h, w); h, w need not equal H, W."""
        ...


class DepthModelError(FileNotFoundError):
    """A model file or directory is missing or incomplete (the message names the path and files expected)."""

    def __init__(self, backend: str, path: Path | str | None, expected: Iterable[str], how: str) -> None:
        self.backend = backend
        self.path = None if path is None else Path(path)
        self.expected = list(expected)
        where = "no path given" if path is None else f"{path} not found or incomplete"
        msg = f"{backend} depth backend: {where}; expected {', '.join(self.expected)}. {how}"
        super().__init__(msg)


class DepthInputError(ValueError):
    """A frame that is not an RGB uint8 image."""


def check_rgb(rgb: np.ndarray) -> np.ndarray:
    """Refuse anything but a non-empty RGB uint8 (H, W, 3) array."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", type(rgb).__name__)
        raise DepthInputError(f"expected an RGB uint8 image (H, W, 3), got {dtype} {shape}")
    if rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise DepthInputError(f"frame of {rgb.shape[1]}x{rgb.shape[0]} is too small")
    return rgb
