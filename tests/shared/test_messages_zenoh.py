"""Every message kind over two real Zenoh sessions on loopback, and bad input at the receiver."""

from __future__ import annotations

import json
import os
import threading
from functools import partial
from typing import Any

import cv2
import msgspec
import numpy as np
import pytest
import zenoh

from shared.camera import decode_jpeg, encode_jpeg
from shared.keys import Keyspace
from shared.messages import (
    CameraHeader,
    Decision,
    EmergencyCmd,
    Event,
    GoCmd,
    Heartbeat,
    LandCmd,
    Message,
    MessageError,
    MoveCmd,
    RcCmd,
    ReleaseCmd,
    Sequencer,
    State,
    StopCmd,
    TakeoffCmd,
    decode,
    decode_command,
    encode,
)
from shared.transport import MessageInbox, wait_matching, wait_until
from tests.conftest import reliable_publisher

KEYS = Keyspace()


def _state() -> State:
    return State(
        flying=True,
        battery_pct=87.0,
        height_cm=101.0,
        yaw_deg=-12.5,
        pitch_deg=1.0,
        roll_deg=-2.0,
        vel_cm_s=[10.0, 0.0, -1.0],
        tof_cm=99.0,
        pose_m=[1.0, 2.0, 1.0],
        collided=False,
    )


ALL_MESSAGES: list[tuple[str, Message]] = [
    ("state", _state()),
    ("event", Event(code="collision", text="wall ahead", origin="sim", cause="collision")),
    (
        "event",
        Event(code="completed", text="ok land", origin="sim", cmd_source="pilot", cmd_seq=3, cmd_kind="land"),
    ),
    ("decision", Decision(action=24, probs=[1 / 49] * 49, latency_ms={"depth": 3.1, "policy": 2.0})),
    ("heartbeat", Heartbeat()),
    ("cmd", RcCmd(lr=-10, fb=80, ud=5, yaw=-30, ttl_ms=250)),
    ("cmd", MoveCmd(op="forward", cm=40)),
    ("cmd", MoveCmd(op="ccw", deg=13, source="operator")),
    ("cmd", GoCmd(x=40, y=0, z=-12, speed=60)),
    ("cmd", TakeoffCmd()),
    ("cmd", LandCmd()),
    ("cmd", StopCmd()),
    ("cmd", EmergencyCmd(source="operator")),
    ("cmd", ReleaseCmd(source="operator")),
]

DECODERS: dict[str, Any] = {
    "state": partial(decode, type_=State),
    "event": partial(decode, type_=Event),
    "decision": partial(decode, type_=Decision),
    "heartbeat": partial(decode, type_=Heartbeat),
    "cmd": decode_command,
}
KEY_OF: dict[str, str] = {
    "state": KEYS.state(),
    "event": KEYS.event("sim"),
    "decision": KEYS.decision(),
    "heartbeat": KEYS.heartbeat(),
    "cmd": KEYS.cmd("pilot"),
}


def test_every_message_kind_round_trips(zenoh_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = zenoh_pair
    seq = Sequencer()
    got: list[Message] = []
    lock = threading.Lock()

    def on(msg: Message, _s: zenoh.Sample) -> None:
        with lock:
            got.append(msg)

    leaves = sorted(set(k for k, _ in ALL_MESSAGES))
    inboxes = [MessageInbox(b, KEY_OF[leaf], DECODERS[leaf], on) for leaf in leaves]
    pubs = {leaf: reliable_publisher(a, KEY_OF[leaf]) for leaf in leaves}
    for p in pubs.values():
        assert wait_matching(p, 5.0)
    sent = []
    for leaf, msg in ALL_MESSAGES:
        seq.stamp(msg)
        sent.append(msg)
        pubs[leaf].put(encode(msg))
    assert wait_until(lambda: len(got) == len(sent), 5.0), f"got {len(got)} of {len(sent)}"
    assert sorted(got, key=lambda m: m.seq) == sent
    # Same bytes out as in: one codec on both sides.
    assert [encode(m) for m in sorted(got, key=lambda m: m.seq)] == [encode(m) for m in sent]
    for ib in inboxes:
        assert ib.drops.total == 0


def test_camera_payload_is_raw_jpeg_with_header_attachment(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = zenoh_pair
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    box: list[zenoh.Sample] = []
    sub = b.declare_subscriber(KEYS.camera(), box.append)
    pub = a.declare_publisher(KEYS.camera())
    assert wait_matching(pub, 5.0)
    header = Sequencer().stamp(CameraHeader(width=320, height=240))
    pub.put(encode_jpeg(img), encoding=zenoh.Encoding.IMAGE_JPEG, attachment=encode(header))
    assert wait_until(lambda: len(box) == 1, 5.0)
    sample = box[0]
    raw = sample.payload.to_bytes()
    assert raw[:2] == b"\xff\xd8"  # a JPEG SOI marker: raw bytes, no wrapping
    opened = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    assert opened is not None and opened.shape == (240, 320, 3)
    assert sample.attachment is not None
    hdr = decode(sample.attachment.to_bytes(), CameraHeader)
    assert (hdr.width, hdr.height, hdr.seq) == (320, 240, header.seq)
    assert decode_jpeg(raw, hdr).shape == (240, 320, 3)
    sub.undeclare()


BAD_COMMANDS: list[tuple[bytes, str]] = [
    # Random bytes, but never a JSON value's first byte: msgspec validates as it parses, so bytes that
    # begin like a number would be refused as the wrong type, not as malformed (1 run in 15).
    (b"\xff" + os.urandom(63), "malformed"),
    (b'{"kind": "rc", "fb": 10', "malformed"),
    (b'{"v": 7, "kind": "land"}', "version"),
    (b'{"kind": "go", "x": 50}', "missing_field"),
    (b'{"kind": "rc", "fb": 250, "ttl_ms": 100}', "out_of_range"),
    (b'{"kind": "move", "op": "forward", "cm": 5}', "out_of_range"),
    (b'{"kind": "move", "op": "cw", "deg": 400}', "out_of_range"),
    (b'{"kind": "go", "x": 10, "y": 10, "z": 10}', "out_of_range"),
    (b'{"kind": "rc", "fb": "fast", "ttl_ms": 100}', "bad_type"),
    (b'{"kind": "warp"}', "bad_value"),
    (b'{"kind": "rc", "fb": 10, "ttl_ms": 1001}', "out_of_range"),  # rc on the wire: ttl <= 1000
    (b'{"v": 1, "kind": "land"}', "version"),  # commands are at version 2
    # Over the command limit, under the reassembly limit (a larger one never leaves Zenoh:
    # tests/shared/test_codec_limits.py).
    (b"x" * (5 * 1024 * 1024), "too_large"),
]


@pytest.mark.parametrize(("payload", "kind"), BAD_COMMANDS, ids=[k for _, k in BAD_COMMANDS])
def test_bad_command_has_a_clear_reason(payload: bytes, kind: str) -> None:
    with pytest.raises(MessageError) as e:
        decode_command(payload)
    assert e.value.kind == kind
    assert e.value.reason  # a sentence a person can read
    if kind == "out_of_range":
        assert any(w in e.value.reason for w in ("<=", ">=", "range", "inside"))


def test_receiver_counts_bad_input_and_keeps_working(zenoh_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = zenoh_pair
    good: list[Any] = []
    inbox = MessageInbox(b, KEYS.cmd("pilot"), decode_command, lambda m, _s: good.append(m))
    # BLOCK, so that the 5 MB payload really reaches the receiver instead of being dropped by
    # Zenoh's congestion control: the receiver, not the transport, must be what rejects it.
    pub = reliable_publisher(a, KEYS.cmd("pilot"))
    assert wait_matching(pub, 5.0)
    for payload, _ in BAD_COMMANDS:
        pub.put(payload)
    ok = Sequencer().stamp(StopCmd())
    pub.put(encode(ok))
    assert wait_until(lambda: len(good) == 1, 10.0), dict(inbox.drops.counts)
    assert good[0] == ok
    assert wait_until(lambda: inbox.drops.total == len(BAD_COMMANDS), 5.0)
    expected: dict[str, int] = {}
    for _, k in BAD_COMMANDS:
        expected[k] = expected.get(k, 0) + 1
    assert dict(inbox.drops.counts) == expected


def test_handler_exception_does_not_kill_subscription(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = zenoh_pair
    seen: list[int] = []

    def handler(m: Heartbeat, _s: zenoh.Sample) -> None:
        seen.append(m.seq)
        if m.seq == 1:
            raise RuntimeError("boom")

    inbox = MessageInbox(b, KEYS.heartbeat(), partial(decode, type_=Heartbeat), handler)
    pub = reliable_publisher(a, KEYS.heartbeat())
    assert wait_matching(pub, 5.0)
    seq = Sequencer()
    for _ in range(3):
        pub.put(encode(seq.stamp(Heartbeat())))
    assert wait_until(lambda: seen == [1, 2, 3], 5.0)
    assert inbox.drops.counts["handler_error"] == 1


def test_attachment_header_json_fields() -> None:
    hdr = Sequencer().stamp(CameraHeader(width=960, height=720))
    d = json.loads(encode(hdr))
    assert {"v", "seq", "stamp_ns", "width", "height"} <= d.keys()


def test_each_type_has_its_own_version() -> None:
    """Bumping events and commands to v2 leaves v1 state readable (old recordings replay)."""
    st = decode(encode(_state()), State)
    assert st.v == 1 and State.VERSION == 1 and Event.VERSION == 2 and StopCmd.VERSION == 2
    with pytest.raises(MessageError) as e:
        decode(b'{"v": 1, "kind": "collision", "reason": "old event", "origin": "sim"}', Event)
    assert e.value.kind == "version" and "Event" in e.value.reason


def test_landing_cause_is_typed_optional_and_readable_both_ways() -> None:
    """State's landing_cause (session 12) is a Cause or absent: an older sender's state (without it)
    decodes to None, a newer one round-trips, and a cause that is no Cause is refused by name."""
    old = msgspec.json.encode(
        {k: v for k, v in msgspec.structs.asdict(_state()).items() if k != "landing_cause"}
    )
    assert b"landing_cause" not in old and decode(old, State).landing_cause is None
    st = _state()
    st.landing_cause = "pilot_lost"
    assert decode(encode(st), State).landing_cause == "pilot_lost"
    bad = encode(st).replace(b'"pilot_lost"', b'"tired"')
    with pytest.raises(MessageError) as e:
        decode(bad, State)
    assert "landing_cause" in e.value.reason
