"""The simulator's truth-depth sample: one encoder (node, emulator), one decoder (gcs sim-truth)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.messages import MessageError, TruthDepthHeader, decode
from shared.truth_depth import decode_truth_depth, encode_truth_depth


def test_a_sample_round_trips_with_its_typed_header() -> None:
    depth = np.linspace(0.3, 9.0, 12 * 16, dtype=np.float32).reshape(12, 16)
    payload, att = encode_truth_depth(depth, seq=41, stamp_ns=123, dtype="float32")
    head = decode(att, TruthDepthHeader)
    assert (head.width, head.height, head.dtype, head.seq, head.unit) == (16, 12, "float32", 41, "m")
    back, head2 = decode_truth_depth(payload, att)
    np.testing.assert_array_equal(back, depth)
    assert head2 == head and back.dtype == np.float32
    payload16, att16 = encode_truth_depth(depth, seq=42, stamp_ns=124)  # the default: float16
    assert len(payload16) == depth.size * 2
    np.testing.assert_allclose(decode_truth_depth(payload16, att16)[0], depth, rtol=1e-3)


@pytest.mark.parametrize(
    ("payload", "att", "kind"),
    [
        (b"\x00" * 8, None, "missing"),
        (b"\x00" * 8, b'{"width": 4, "height": 2, "dtype": "float16"}', "size"),  # 8 bytes of 16
        (b"\x00" * 8, b'{"width": 100000, "height": 1}', "out_of_range"),  # over the header's bound
        (b"\x00" * 8, b"[" * 5000, "too_large"),
        (b"\x00" * 8, b'{"width": 2, "height": 1, "dtype": "uint16"}', "invalid"),
    ],
)
def test_bad_samples_are_message_errors(payload: bytes, att: bytes | None, kind: str) -> None:
    with pytest.raises(MessageError) as e:
        decode_truth_depth(payload, att)
    assert e.value.kind == kind, e.value.reason
