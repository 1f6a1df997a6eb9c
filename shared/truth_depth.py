"""The simulator's true depth on ``Keyspace.truth_depth()``: one encoder, one decoder.

A sample is the raw little-endian metric depth (row-major ``height`` x ``width``, metres) with a
:class:`shared.messages.TruthDepthHeader` as its JSON attachment; ``seq`` is the camera frame's it
was rendered with, so a pilot flying on ``--depth sim-truth`` pairs truth and frame. The
simulator node and the Tello emulator publish with :func:`encode_truth_depth`; the GCS's
``sim-truth`` backend reads with :func:`decode_truth_depth`. Diagnosis only: a real Tello has no
such source (the edge never sends it, and never imports this module).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shared.keys import ATTACHMENT_LIMIT
from shared.messages import DepthDtype, MessageError, TruthDepthHeader, decode, encode

#: Each header dtype's little-endian numpy type.
NUMPY_DTYPES: dict[str, str] = {"float16": "<f2", "float32": "<f4"}


def encode_truth_depth(
    depth: np.ndarray, seq: int, stamp_ns: int, dtype: DepthDtype = "float16"
) -> tuple[bytes, bytes]:
    """(payload, attachment) of one truth-depth sample of the (H, W) metric ``depth``."""
    h, w = depth.shape
    head = TruthDepthHeader(seq=seq, stamp_ns=stamp_ns, width=w, height=h, dtype=dtype)
    return np.ascontiguousarray(depth, dtype=NUMPY_DTYPES[dtype]).tobytes(), encode(head)


class Payload(Protocol):
    """A sample's payload not yet copied out (``zenoh.ZBytes``): its length is known for free."""

    def __len__(self) -> int: ...

    def to_bytes(self) -> bytes: ...


def decode_truth_depth(
    payload: bytes | Payload, attachment: bytes | None
) -> tuple[np.ndarray, TruthDepthHeader]:
    """(metric depth float32 (H, W), its header); a :class:`MessageError` for anything else.

    The header is checked (size, nesting, types, the size bounds of ``TruthDepthHeader``) and the
    payload's length against it before any array is made, and before a Zenoh payload is copied
    out: a forged sample up to the key's 16 MB limit costs a length check, not a copy."""
    if attachment is None:
        raise MessageError("missing", "truth depth without its header attachment {width, height, dtype}")
    head = decode(attachment, TruthDepthHeader, ATTACHMENT_LIMIT)
    np_dtype = np.dtype(NUMPY_DTYPES[head.dtype])
    want = head.width * head.height * np_dtype.itemsize
    if len(payload) != want:
        raise MessageError(
            "size", f"truth depth of {len(payload)} bytes, its header says {head.width}x{head.height} "
            f"{head.dtype} ({want} bytes)",
        )  # fmt: skip
    raw = payload if isinstance(payload, bytes) else payload.to_bytes()
    depth = np.frombuffer(raw, dtype=np_dtype).reshape(head.height, head.width).astype(np.float32)
    return depth, head
