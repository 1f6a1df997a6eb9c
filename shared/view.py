"""The policy's view: one function turns any depth source into the 128x128 policy input.

Input is metric depth (metres; the simulator) or relative inverse depth (Depth Anything, the
student: their raw output). Output is relative inverse depth in [0, 1]: 1 = nearest in this
frame, 0 = farthest, ``v = clip((inv - lo) / max(hi - lo, span_min), 0, 1)`` with ``lo, hi`` the
frame's 2nd and 98th percentiles of inverse depth. The 4:3 image is squashed to 128x128 (full
field of view), the same way for every source.

The view contract is versioned (:class:`ViewContract`, recorded in every policy file):

- **version 1** (``inverse-p2-p98``): as above. A flat wall filling the frame square-on has
  ``hi - lo`` near 0, so the whole frame sits at ``lo`` and reads as *far* (testbed-high crashes,
  docs/results.md): per-frame normalisation throws the scale away.
- **version 2** (``inverse-p2-p98-far-ref``): the far reference is never nearer than
  ``far_ref_m``: ``lo = min(p2, 1 / far_ref_m)``. A frame that sees anything beyond ``far_ref_m``
  gets exactly the version-1 view; a frame whose every point is nearer (the wall filling it) is
  shown near, in proportion to how near it is. It needs metric depth (the simulator, or a metric
  estimator): relative depth has no scale to compare ``far_ref_m`` with, so a version-2 view of
  it is refused (:func:`check_view_source`), never silently made.

Policy files written before versioning carry no ``version`` and read as version 1
(:meth:`ViewContract.from_dict`); a version this build does not know is refused, naming the ones
it reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Literal

import cv2
import numpy as np

from shared.dataclass_cli import checked_fields

VIEW_SIZE = 128
DepthKind = Literal["metric", "inverse"]
#: Metric depth below this is treated as this (m); keeps 1/d finite at contact.
MIN_METRIC_M = 0.05
#: Minimum span for metric sources, in 1/m: a wall 3-4 m away everywhere stays nearly flat.
METRIC_SPAN_MIN = 0.05


#: View contract versions this build makes and reads (module docstring).
VIEW_VERSIONS = (1, 2)
#: The normalisation named by each version.
NORMALISATIONS = {1: "inverse-p2-p98", 2: "inverse-p2-p98-far-ref"}
#: Version 2's far reference (m): a frame seeing nothing beyond it is shown by how near it is.
FAR_REF_M = 5.0


class ViewContractError(ValueError):
    """A view contract this build cannot make or read (unknown version, inconsistent fields)."""


@dataclass(frozen=True)
class ViewContract:
    """What a trained policy saw; recorded in every policy file and checked at load."""

    size: int = VIEW_SIZE
    normalisation: str = NORMALISATIONS[1]
    low_pct: float = 2.0
    high_pct: float = 98.0
    resize: str = "squash-area"
    #: The contract's version (:data:`VIEW_VERSIONS`).
    version: int = 1
    #: Version 2: the far reference (m) that caps the low percentile; 0 in version 1.
    far_ref_m: float = 0.0

    def __post_init__(self) -> None:
        if self.version not in VIEW_VERSIONS:
            raise ViewContractError(
                f"view contract version {self.version!r}: this build makes and reads versions "
                f"{', '.join(map(str, VIEW_VERSIONS))} (a newer mavnav wrote it?)"
            )
        if self.normalisation != NORMALISATIONS[self.version]:
            raise ViewContractError(
                f"view contract version {self.version} normalises {NORMALISATIONS[self.version]!r}, "
                f"not {self.normalisation!r}"
            )
        if (self.far_ref_m > 0) != (self.version >= 2):
            raise ViewContractError(
                f"view contract version {self.version}: far_ref_m must be "
                f"{'> 0' if self.version >= 2 else '0'}, got {self.far_ref_m}"
            )

    @property
    def needs_metric(self) -> bool:
        """Whether the view needs metric depth (version 2 compares depth with ``far_ref_m``)."""
        return self.version >= 2

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ViewContract:
        """A recorded contract; one without ``version`` was written before versioning: version 1."""
        try:
            return cls(**checked_fields(cls, dict(data), "view contract"))
        except ViewContractError:
            raise
        except (TypeError, ValueError) as e:
            raise ViewContractError(str(e)) from None


DEFAULT_CONTRACT = ViewContract()
#: Version 2 (module docstring).
FAR_REF_CONTRACT = ViewContract(version=2, normalisation=NORMALISATIONS[2], far_ref_m=FAR_REF_M)


def contract_for_version(version: int) -> ViewContract:
    """This build's contract of ``version`` (1 or 2)."""
    if version == 1:
        return DEFAULT_CONTRACT
    if version == 2:
        return FAR_REF_CONTRACT
    raise ViewContractError(f"view contract version {version!r}: this build makes versions {VIEW_VERSIONS}")


def check_view_source(contract: ViewContract, kind: DepthKind, source: str = "this depth source") -> None:
    """Refuse (ViewContractError) a view ``contract`` that depth of ``kind`` cannot make."""
    if contract.needs_metric and kind != "metric":
        raise ViewContractError(
            f"view contract version {contract.version} compares depth with {contract.far_ref_m} m, "
            f"so it needs metric depth; {source} gives {kind} depth (no scale): fly a version-1 "
            "policy on it, or a metric depth source"
        )


def resize_to_view(img: np.ndarray, size: int = VIEW_SIZE) -> np.ndarray:
    """Squash an image (any aspect) to size x size: area averaging down, bilinear up."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    interp = cv2.INTER_AREA if (h >= size and w >= size) else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def to_inverse(depth: np.ndarray, kind: DepthKind) -> np.ndarray:
    """Inverse depth (float32): 1/m for metric input (non-finite or <= 0 = infinitely far)."""
    d = np.asarray(depth, dtype=np.float32)
    if kind == "inverse":
        return np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    if kind != "metric":
        raise ValueError(f"unknown depth kind {kind!r}")
    inv = np.zeros_like(d)
    good = np.isfinite(d) & (d > 0)
    inv[good] = 1.0 / np.maximum(d[good], MIN_METRIC_M)
    return inv


#: Metric inverse depth (1/m) is floored here before its reciprocal: a metric estimator's output
#: of 0 (or below) reads as 1 km, far (the metric student's backend, its ONNX export, the sim's
#: metric estimator-error model).
MIN_INVERSE = 1e-3


def metres_from_inverse(inv: np.ndarray) -> np.ndarray:
    """Metric depth (m) from inverse depth in 1/m, float32; 1 km at most."""
    return np.reciprocal(np.maximum(np.asarray(inv, dtype=np.float32), np.float32(MIN_INVERSE)))


def depth_to_view(
    depth: np.ndarray,
    kind: DepthKind,
    span_min: float,
    size: int = VIEW_SIZE,
    contract: ViewContract = DEFAULT_CONTRACT,
) -> np.ndarray:
    """The policy view, float32 (size, size) in [0, 1]."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be 2-D (H, W), got shape {depth.shape}")
    if span_min <= 0:
        raise ValueError("span_min must be > 0")
    check_view_source(contract, kind)
    inv = resize_to_view(to_inverse(depth, kind), size)
    lo, hi = (float(x) for x in np.percentile(inv, [contract.low_pct, contract.high_pct]))
    if contract.far_ref_m > 0:
        # Version 2: nothing nearer than far_ref_m can be the frame's "farthest".
        lo = min(lo, 1.0 / contract.far_ref_m)
    span = max(hi - lo, span_min)
    out = (inv - np.float32(lo)) / np.float32(span)
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)


def view_to_uint8(view: np.ndarray) -> np.ndarray:
    """The wire and rollout-buffer form: uint8 0..255."""
    return np.round(np.clip(view, 0.0, 1.0) * 255.0).astype(np.uint8)


def view_from_uint8(view: np.ndarray) -> np.ndarray:
    return view.astype(np.float32) / 255.0
