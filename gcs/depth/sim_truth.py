"""``sim-truth``: the simulator's own metric depth, for diagnosis and comparison only.

The GCS cannot render; ``python -m sim --publish-depth`` publishes each frame's metric depth on
``Keyspace.truth_depth()``. This backend holds the newest one: feed it with :meth:`set_truth`
(or let :meth:`attach` subscribe), then :meth:`estimate` returns it whatever RGB it is given.
It is labelled ``diagnosis_only``: a real vehicle has no such source.

Payloads understood by :func:`decode_truth_depth`:
- what the simulator node and the Tello emulator publish (``shared.truth_depth``, the one
  format: raw little-endian float16/float32 with a typed ``TruthDepthHeader`` attachment);
  its ``seq`` is the camera frame's header ``seq``, kept as :attr:`SimTruthBackend.seq` so the
  pilot can pair truth and frame;
- ``.npy`` bytes (``numpy.save`` of a float16/float32 (H, W) array in metres: test rigs).

Nothing in a payload is trusted before it is checked: the key's size limit
(``shared.keys.PAYLOAD_LIMITS``) in the Zenoh callback, the attachment's size and nesting, and
the stated shape (attachment or ``.npy`` header) against ``_MAX_PIXELS`` and the payload's
length, before any array is made (``np.load`` would allocate what a forged header claims).
"""

from __future__ import annotations

import io
import logging
import threading
import time
from typing import Any

import numpy as np

from gcs.depth.base import DepthOutput
from shared.messages import DropCounter, MessageError
from shared.transport import safe_callback
from shared.truth_depth import Payload
from shared.truth_depth import decode_truth_depth as shared_decode_truth_depth
from shared.view import METRIC_SPAN_MIN

log = logging.getLogger(__name__)

_NPY_MAGIC = b"\x93NUMPY"
_MAX_PIXELS = 4096 * 4096


class TruthDepthError(ValueError):
    """A truth-depth payload that cannot be read."""


class TruthUnavailableError(RuntimeError):
    """``estimate`` was called before any truth depth arrived (or the newest is too old)."""


def decode_truth_depth(payload: bytes, attachment: bytes | str | None = None) -> np.ndarray:
    """Metric depth (float32, metres, (H, W)) from a simulator truth-depth payload."""
    return decode_truth_sample(payload, attachment)[0]


def decode_truth_sample(
    payload: bytes | Payload, attachment: bytes | str | None
) -> tuple[np.ndarray, int | None]:
    """(metric depth, the camera frame's seq, None for a ``.npy`` payload); TruthDepthError else.

    A Zenoh payload (``Payload``) with a header is copied out only once its length matches the
    header; one without (a ``.npy`` file's bytes) is copied to be read."""
    raw = attachment.encode() if isinstance(attachment, str) else attachment
    if raw is None:
        data = payload if isinstance(payload, bytes) else payload.to_bytes()
        if data[:6] == _NPY_MAGIC:
            return _decode_npy(data), None
        payload = data
    try:
        depth, head = shared_decode_truth_depth(payload, raw)
    except MessageError as e:
        raise TruthDepthError(f"truth depth: {e.reason}") from None
    return depth, head.seq


def _decode_npy(payload: bytes) -> np.ndarray:
    """A 2-D float16/float32 ``.npy`` array, its header checked before any array is allocated."""
    fmt = np.lib.format
    f = io.BytesIO(payload)
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:
            raise TruthDepthError(f".npy version {version} not supported")
    except (ValueError, SyntaxError, TypeError) as e:
        raise TruthDepthError(f"bad .npy truth depth header: {e}") from e
    if len(shape) != 2:
        raise TruthDepthError(f"truth depth must be 2-D, got shape {shape}")
    h, w = int(shape[0]), int(shape[1])
    if not (0 < w * h <= _MAX_PIXELS):
        raise TruthDepthError(f"bad truth-depth size {w}x{h}")
    if dtype not in (np.dtype("<f2"), np.dtype("<f4"), np.dtype(">f2"), np.dtype(">f4")):
        raise TruthDepthError(f"unsupported .npy truth-depth dtype {dtype}")
    start = f.tell()
    if len(payload) - start != w * h * dtype.itemsize:
        raise TruthDepthError(f".npy truth depth of {len(payload)} bytes does not match {w}x{h} {dtype}")
    arr = np.frombuffer(payload, dtype=dtype, offset=start).reshape((h, w), order="F" if fortran else "C")
    return arr.astype(np.float32)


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
        self.drops = DropCounter("sim-truth depth", log)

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
                depth, seq = decode_truth_sample(sample.payload, att)
                self.set_truth(depth, seq)
            except TruthDepthError as e:
                self.dropped += 1
                self.drops.drop("bad_truth", str(e))

        # On Zenoh's receive thread (not a separate Python thread): the simulator publishes each
        # depth just before its frame, and this keeps the depth set before that frame is handled.
        # safe_callback: the key's size limit first, and nothing raises into Zenoh.
        guarded = safe_callback(on_sample, self.drops)
        self._sub = session.declare_subscriber(key, zenoh.handlers.Callback(guarded, indirect=False))

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
