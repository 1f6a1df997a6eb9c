"""``sim-truth``: the simulator's own metric depth, for diagnosis and comparison only.

The GCS cannot render; ``python -m sim --publish-depth`` publishes each frame's metric depth on
``Keyspace.truth_depth()``. This backend holds the newest one: feed it with :meth:`set_truth`
(or let :meth:`attach` subscribe), then :meth:`estimate` returns it whatever RGB it is given.
It is labelled ``diagnosis_only``: a real vehicle has no such source.

Payloads understood by :func:`decode_truth_depth`:
- what ``sim/node.py`` publishes: raw little-endian pixels with a JSON attachment
  ``{"width", "height", "dtype", "seq", ...}``, dtype ``float16`` (its default), ``float32`` or
  ``uint16`` (then millimetres, or ``"scale"`` metres per unit); ``seq`` is the camera frame's
  header ``seq``, kept as :attr:`SimTruthBackend.seq` so the pilot can pair truth and frame;
- ``.npy`` bytes (``numpy.save`` of a float16/float32 (H, W) array in metres).
"""

from __future__ import annotations

import io
import json
import logging
import threading
import time
from typing import Any

import numpy as np

from gcs.depth.base import DepthOutput
from shared.view import METRIC_SPAN_MIN

log = logging.getLogger(__name__)

_NPY_MAGIC = b"\x93NUMPY"
_MAX_PIXELS = 4096 * 4096


class TruthDepthError(ValueError):
    """A truth-depth payload that cannot be read."""


class TruthUnavailableError(RuntimeError):
    """``estimate`` was called before any truth depth arrived (or the newest is too old)."""


def decode_truth_depth(payload: bytes, attachment: bytes | str | dict[str, Any] | None = None) -> np.ndarray:
    """Metric depth (float32, metres, (H, W)) from a simulator truth-depth payload."""
    if payload[:6] == _NPY_MAGIC:
        try:
            arr = np.load(io.BytesIO(payload), allow_pickle=False)
        except ValueError as e:
            raise TruthDepthError(f"bad .npy truth depth: {e}") from e
        if arr.ndim != 2:
            raise TruthDepthError(f"truth depth must be 2-D, got shape {arr.shape}")
        return arr.astype(np.float32, copy=False)
    if attachment is None:
        raise TruthDepthError("raw truth depth needs a JSON attachment {width, height, dtype}")
    head = attachment if isinstance(attachment, dict) else json.loads(attachment)
    try:
        w, h, dtype = int(head["width"]), int(head["height"]), str(head.get("dtype", "float32"))
    except (KeyError, TypeError, ValueError) as e:
        raise TruthDepthError(f"bad truth-depth header {head!r}: {e}") from e
    if not (0 < w * h <= _MAX_PIXELS):
        raise TruthDepthError(f"bad truth-depth size {w}x{h}")
    if dtype not in ("float32", "float16", "uint16"):
        raise TruthDepthError(f"unsupported truth-depth dtype {dtype!r}")
    np_dtype = np.dtype(dtype).newbyteorder("<")
    if len(payload) != w * h * np_dtype.itemsize:
        raise TruthDepthError(f"truth depth of {len(payload)} bytes does not match {w}x{h} {dtype}")
    arr = np.frombuffer(payload, dtype=np_dtype).reshape(h, w).astype(np.float32)
    if dtype == "uint16":
        arr *= float(head.get("scale", 0.001))
    return arr


class SimTruthBackend:
    """The newest simulator truth depth, returned by :meth:`estimate` (diagnosis only)."""

    name = "sim-truth"
    kind: DepthOutput = "metric"
    span_min = METRIC_SPAN_MIN
    diagnosis_only = True

    def __init__(self, max_age_s: float | None = None) -> None:
        #: Truth older than this (since arrival, on this machine's clock) is refused; None = any age.
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._depth: np.ndarray | None = None
        self._arrived = 0.0
        self._sub: Any = None
        #: The camera ``seq`` the newest truth belongs to (None when not given).
        self.seq: int | None = None
        self.received = 0
        self.dropped = 0

    def set_truth(self, depth_m: np.ndarray, seq: int | None = None) -> None:
        """Store the newest truth depth (metres, (H, W)); ``seq``: its camera frame's seq."""
        d = np.asarray(depth_m, dtype=np.float32)
        if d.ndim != 2:
            raise ValueError(f"truth depth must be 2-D (H, W), got shape {d.shape}")
        with self._lock:
            self._depth = d
            self.seq = seq
            self._arrived = time.monotonic()
            self.received += 1

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        """The newest truth depth (the RGB is ignored: the simulator rendered both together)."""
        with self._lock:
            depth, arrived = self._depth, self._arrived
        if depth is None:
            raise TruthUnavailableError(
                "no simulator truth depth received yet (is the simulator run with --publish-depth?)"
            )
        if self.max_age_s is not None and time.monotonic() - arrived > self.max_age_s:
            raise TruthUnavailableError(f"newest truth depth is older than {self.max_age_s} s")
        return depth

    def attach(self, session: Any, key: str) -> None:
        """Subscribe to ``key`` (``Keyspace.truth_depth()``) on a Zenoh session and feed ourselves."""
        import zenoh

        def on_sample(sample: Any) -> None:
            att = None if sample.attachment is None else sample.attachment.to_bytes()
            try:
                depth = decode_truth_depth(sample.payload.to_bytes(), att)
                seq = None
                if att:
                    head = json.loads(att)
                    seq = int(head["seq"]) if isinstance(head, dict) and "seq" in head else None
                self.set_truth(depth, seq)
            except (TruthDepthError, ValueError, TypeError) as e:
                self.dropped += 1
                if self.dropped == 1:
                    log.warning("dropping bad truth depth on %s: %s", key, e)

        # On Zenoh's receive thread (not a separate Python thread): the simulator publishes each
        # depth just before its frame, and this keeps the depth set before that frame is handled.
        self._sub = session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False))

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
