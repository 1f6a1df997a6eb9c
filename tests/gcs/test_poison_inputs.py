"""The pilot's inputs (camera, state, event, cmd, truth depth) take poison as counted drops."""

from __future__ import annotations

import io
import struct
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from gcs.depth.sim_truth import SimTruthBackend, TruthDepthError, decode_truth_depth
from gcs.pilot.pipeline import Frame, FrameSlot, Pipeline
from gcs.pilot.vehicle import VehicleWatch
from shared.camera import encode_jpeg
from shared.keys import PAYLOAD_LIMITS, Keyspace
from shared.messages import CameraHeader, encode
from shared.transport import wait_matching, wait_until
from tests.conftest import reliable_publisher

KEYS = Keyspace(vehicle="poisonpilot")
DEEP = b"[" * 1000 + b"]" * 1000


def forged_npy(shape: tuple[int, int]) -> bytes:
    """A .npy header claiming ``shape`` float32, followed by almost no data."""
    buf = io.BytesIO()
    np.save(buf, np.zeros((2, 2), np.float32))
    raw = buf.getvalue().replace(b"(2, 2)", str(shape).encode(), 1)
    return raw[:-16]


def test_forged_npy_header_is_refused_before_any_allocation() -> None:
    t0 = time.perf_counter()
    with pytest.raises(TruthDepthError):
        decode_truth_depth(forged_npy((100_000, 100_000)))  # np.load would allocate 40 GB
    with pytest.raises(TruthDepthError):
        decode_truth_depth(forged_npy((64, 64)))  # plausible shape, too little data
    assert time.perf_counter() - t0 < 1.0
    with pytest.raises(TruthDepthError):
        decode_truth_depth(b"\x00" * 64, DEEP)
    with pytest.raises(TruthDepthError):
        decode_truth_depth(b"\x00" * 64, b'{"width": 1' + b"0" * 400 + b', "height": 1}')
    good = io.BytesIO()
    np.save(good, np.ones((3, 4), np.float16))
    assert decode_truth_depth(good.getvalue()).shape == (3, 4)


class _Actor:
    name = "fixed"

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        return 24, np.full(49, 1 / 49)


class _Depth:
    name = "flat"
    kind: Any = "metric"
    span_min = 0.5

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        return np.ones(rgb.shape[:2], np.float32)


def test_pipeline_drops_poison_frames() -> None:
    pipe = Pipeline(_Depth(), _Actor())
    jpeg = bytearray(encode_jpeg(np.zeros((16, 16, 3), np.uint8)))
    i = jpeg.index(b"\xff\xc0")
    bomb = bytes(jpeg[: i + 5] + struct.pack(">HH", 16000, 16000) + jpeg[i + 9 :])
    header = encode(CameraHeader(width=16, height=16))
    cases = [
        (bomb, header),
        (bytes(jpeg), DEEP),
        (bytes(jpeg), b'{"width": 16, "height": 16, "seq": 18446744073709551616}'),
        (np.random.default_rng(0).bytes(3000), None),
    ]
    for k, (payload, att) in enumerate(cases):
        assert pipe.decide(Frame(payload, att, time.monotonic_ns(), k + 1)) is None
    assert pipe.drops.total == len(cases)
    assert pipe.decide(Frame(bytes(jpeg), header, time.monotonic_ns(), 9)) is not None


def test_pilot_subscriptions_count_poison(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    a, b = zenoh_pair
    watch = VehicleWatch(b, KEYS)
    slot = FrameSlot(b, KEYS.camera())
    truth = SimTruthBackend()
    truth.attach(b, KEYS.truth_depth())
    pubs = {k: reliable_publisher(a, k) for k in (KEYS.state(), KEYS.event("sim"), KEYS.cmd("operator"))}
    cam = reliable_publisher(a, KEYS.camera())
    dep = reliable_publisher(a, KEYS.truth_depth())
    for p in [*pubs.values(), cam, dep]:
        assert wait_matching(p, 5.0)
    big = bytes(5_000_000)
    for p in pubs.values():
        for payload in (DEEP, big, b'{"seq": 18446744073709551616}', b"\xff\xfe"):
            p.put(payload)
    cam.put(big)
    cam.put(b"\xff\xd8", attachment=b" " * 10_000)
    dep.put(bytes(PAYLOAD_LIMITS["sim/depth"] + 1))  # one over the key's limit, under reassembly's
    dep.put(forged_npy((100_000, 100_000)))
    dep.put(b"\x00" * 64, attachment=DEEP)
    assert wait_until(lambda: watch.drops.total == 12, 10.0), dict(watch.drops.counts)
    assert wait_until(lambda: slot.received == 2 and truth.drops.total == 3, 10.0), (
        slot.received,
        dict(truth.drops.counts),
    )
    assert truth.received == 0
    # Refused on arrival, not copied: the pipeline counts them (the pilot holds for bad frames).
    frame = slot.latest()
    assert frame is not None and frame.payload == b"" and frame.refused is not None
    assert frame.refused[0] == "attachment_too_large"
    pipe = Pipeline(_Depth(), _Actor())
    assert pipe.decide(frame) is None and pipe.drops.counts == {"attachment_too_large": 1}
    assert {"state_too_large", "event_too_deep", "cmd_malformed"} <= set(watch.drops.counts)
    assert "Traceback" not in caplog.text
    watch.close()
    slot.close()
    truth.close()
