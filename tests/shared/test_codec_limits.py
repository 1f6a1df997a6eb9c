"""The codec cannot be crashed: sizes, nesting, integers and image dimensions are bounded before
decoding, and every failure of any type is a counted drop (a :class:`MessageError`)."""

from __future__ import annotations

import contextlib
import logging
import re
import struct
import threading
import time
import zlib
from functools import partial
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from shared.camera import MAX_PIXELS, decode_jpeg, decode_png, encode_jpeg, jpeg_size, png_size
from shared.keys import ATTACHMENT_LIMIT, PAYLOAD_LIMITS, REASSEMBLY_LIMIT, Keyspace, payload_limit
from shared.messages import (
    INT64_MAX,
    MAX_JSON_DEPTH,
    MAX_SEQ,
    CameraHeader,
    Decision,
    DropCounter,
    Event,
    Heartbeat,
    LandCmd,
    MessageError,
    State,
    StopCmd,
    decode,
    decode_command,
    encode,
    json_depth_over,
)
from shared.transport import (
    EventSender,
    MessageInbox,
    ZenohOptions,
    safe_callback,
    wait_matching,
    wait_until,
)
from tests.conftest import REPO, reliable_publisher

KEYS = Keyspace(vehicle="codec")

DEEP = b"[" * 1000 + b"]" * 1000


def deep_command(levels: int = 1000) -> bytes:
    return b'{"kind": "land", "x": ' + b"[" * levels + b"]" * levels + b"}"


def huge_sof_jpeg(w: int = 16000, h: int = 16000) -> bytes:
    """A tiny real JPEG whose frame header was rewritten to claim ``w`` x ``h`` pixels."""
    jpeg = bytearray(encode_jpeg(np.zeros((16, 16, 3), np.uint8)))
    i = jpeg.index(b"\xff\xc0")
    jpeg[i + 5 : i + 9] = struct.pack(">HH", h, w)
    return bytes(jpeg)


def huge_ihdr_png(w: int = 16000, h: int = 16000) -> bytes:
    """A tiny real PNG whose IHDR claims ``w`` x ``h`` pixels (CRC fixed, so only the size is wrong)."""
    ok, buf = cv2.imencode(".png", np.zeros((16, 16), np.uint8))
    assert ok
    png = bytearray(buf.tobytes())
    png[16:24] = struct.pack(">II", w, h)
    png[29:33] = struct.pack(">I", zlib.crc32(bytes(png[12:29])))
    return bytes(png)


# ---------------------------------------------------------------- JSON messages


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (deep_command(), "too_deep"),
        (deep_command(MAX_JSON_DEPTH), "too_deep"),  # the object itself is one level
        (DEEP, "too_deep"),
        (b'{"kind": "land", "seq": 18446744073709551616}', "out_of_range"),  # 2**64
        (b'{"kind": "land", "seq": ' + str(MAX_SEQ + 1).encode() + b"}", "out_of_range"),
        (b'{"kind": "land", "seq": -1}', "out_of_range"),
        (b'{"kind": "land", "stamp_ns": 9223372036854775808}', "out_of_range"),  # 2**63
        (b'{"kind": "land", "v": 1' + b"0" * 400 + b"}", "out_of_range"),
        (b'{"kind": "move", "op": "cw", "deg": 1' + b"0" * 400 + b"}", "out_of_range"),
        (b'{"kind": "rc", "lr": 1e999, "ttl_ms": 100}', "out_of_range"),
        (b"\x00\xff" * 100, "malformed"),
        (b"x" * (PAYLOAD_LIMITS["cmd"] + 1), "too_large"),
    ],
    ids=["deep-1000", "deep-limit", "deep-array", "seq-2**64", "seq-max+1", "seq-neg", "stamp-2**63",
         "v-huge", "deg-huge", "float-inf", "binary", "too-large"],
)  # fmt: skip
def test_poison_commands_are_message_errors(payload: bytes, kind: str) -> None:
    with pytest.raises(MessageError) as e:
        decode_command(payload)
    assert e.value.kind == kind, e.value.reason


def test_bounds_accept_what_we_send() -> None:
    # A seq from the wall clock in microseconds (as the pilot's once was): well inside MAX_SEQ.
    cmd = LandCmd(seq=time.time_ns() // 1000, stamp_ns=time.time_ns())
    assert decode_command(encode(cmd)) == cmd
    assert decode_command(b'{"kind": "land", "seq": ' + str(MAX_SEQ).encode() + b"}").seq == MAX_SEQ
    assert (
        decode_command(b'{"kind": "land", "stamp_ns": ' + str(INT64_MAX).encode() + b"}").stamp_ns
        == INT64_MAX
    )
    # Brackets inside strings are text, not nesting.
    ev = Event(code="info", text="[" * 200 + "{" * 200 + '"\\', origin="sim")
    assert decode(encode(ev), Event) == ev
    # Exactly at the depth limit is fine; one more is not.
    ok = b'{"kind": "land", "x": ' + b"[" * (MAX_JSON_DEPTH - 1) + b"]" * (MAX_JSON_DEPTH - 1) + b"}"
    assert isinstance(decode_command(ok), LandCmd)


def test_depth_scan_is_a_loop_and_cheap() -> None:
    assert not json_depth_over(b'{"a": [1, 2, {"b": [3]}]}')
    assert json_depth_over(b"[" * 100_000)  # would blow any recursive parser's stack
    assert not json_depth_over(b'"' + b"[" * 100 + b'"')
    wide = b"[" + b"[]," * 5000 + b"[]]"  # many brackets, shallow
    t0 = time.perf_counter()
    for _ in range(20):
        assert not json_depth_over(wide)
    assert (time.perf_counter() - t0) / 20 < 0.02


def test_fuzzed_bytes_never_raise_anything_but_message_error() -> None:
    rng = np.random.default_rng(7)
    seeds = [encode(m) for m in (StopCmd(), Heartbeat(), Event(code="info", text="x"))]
    types: list[Any] = [State, Event, Decision, Heartbeat, CameraHeader]
    for i in range(3000):
        base = bytearray(seeds[i % len(seeds)])
        # Flip, insert and cut bytes of valid messages, plus pure noise.
        for _ in range(int(rng.integers(1, 6))):
            pos = int(rng.integers(0, len(base)))
            op = int(rng.integers(0, 3))
            if op == 0:
                base[pos] = int(rng.integers(0, 256))
            elif op == 1:
                base[pos:pos] = bytes(rng.choice(list(b'[]{}",:0123456789e-'), size=int(rng.integers(1, 40))))
            else:
                del base[pos : pos + int(rng.integers(1, 8))]
        for payload in (bytes(base), rng.bytes(int(rng.integers(0, 200)))):
            for t in types:
                with contextlib.suppress(MessageError):
                    decode(payload, t)
            with contextlib.suppress(MessageError):
                decode_command(payload)


# ---------------------------------------------------------------- images


def test_jpeg_dimensions_come_from_the_image_and_are_bounded_before_decoding() -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    jpeg = encode_jpeg(rgb)
    assert jpeg_size(jpeg) == (64, 48)
    ok, prog = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok and jpeg_size(prog.tobytes()) == (64, 48)
    assert decode_jpeg(jpeg, CameraHeader(width=64, height=48)).shape == (48, 64, 3)

    bomb = huge_sof_jpeg()
    assert jpeg_size(bomb) == (16000, 16000) and MAX_PIXELS < 16000 * 16000
    with pytest.raises(MessageError) as e:
        decode_jpeg(bomb)
    assert e.value.kind == "too_large"
    # The header is the sender's word: a small claim cannot vouch for the image.
    with pytest.raises(MessageError) as e:
        decode_jpeg(bomb, CameraHeader(width=16, height=16))
    assert e.value.kind == "too_large"
    with pytest.raises(MessageError) as e:
        decode_jpeg(jpeg, CameraHeader(width=320, height=240))
    assert e.value.kind == "wrong_size"


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"", "empty_frame"),
        (b"\xff\xd8" + b"\xff" * 5000, "corrupt_jpeg"),  # fill bytes for ever: the scan gives up
        (b"\xff\xd8" + b"\xff\xfe\x00\x02" * 2000, "corrupt_jpeg"),  # empty segments for ever
        (b"\xff\xd8\xff\xda\x00\x08" + bytes(100), "corrupt_jpeg"),  # scan before any frame header
        (b"\xff\xd8\xff\xc0\x00\x11\x08\x00", "corrupt_jpeg"),  # truncated frame header
        (huge_ihdr_png(), "not_jpeg"),  # a PNG on the camera key is not decoded at all
        (b"\xff" * (PAYLOAD_LIMITS["camera"] + 1), "too_large"),
    ],
    ids=["empty", "fill", "segments", "sos-first", "truncated", "png", "too-large"],
)
def test_bad_jpeg_is_refused(payload: bytes, kind: str) -> None:
    with pytest.raises(MessageError) as e:
        decode_jpeg(payload)
    assert e.value.kind == kind, e.value.reason


def test_random_bytes_behind_a_jpeg_header_are_a_drop() -> None:
    rng = np.random.default_rng(1)
    jpeg = encode_jpeg(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))
    for i in range(200):
        cut = int(rng.integers(2, len(jpeg)))
        junk = jpeg[:cut] + rng.bytes(int(rng.integers(0, 400)))
        try:
            img = decode_jpeg(junk)
        except MessageError:
            continue
        assert img.shape == (32, 32, 3), i  # a damaged tail may still decode, at its stated size


def test_png_dimensions_come_from_ihdr() -> None:
    view = np.arange(128 * 128, dtype=np.uint32).reshape(128, 128).astype(np.uint8)
    ok, buf = cv2.imencode(".png", view)
    assert ok
    png = buf.tobytes()
    assert png_size(png) == (128, 128)
    assert np.array_equal(decode_png(png), view)
    for payload, kind in [
        (huge_ihdr_png(), "too_large"),
        (huge_ihdr_png(0, 16), "corrupt_image"),
        (encode_jpeg(np.zeros((8, 8, 3), np.uint8)), "not_png"),
        (png[:20], "corrupt_png"),
        (png[:60], "corrupt_png"),
        (b"\x00" * 10, "not_png"),
    ]:
        with pytest.raises(MessageError) as e:
            decode_png(payload)
        assert e.value.kind == kind, (kind, e.value.reason)


def test_payload_limits_table() -> None:
    assert payload_limit(KEYS.cmd("pilot")) == payload_limit(KEYS.cmd("operator")) == PAYLOAD_LIMITS["cmd"]
    assert payload_limit(KEYS.event("edge")) == PAYLOAD_LIMITS["event"]
    assert payload_limit(KEYS.camera()) == PAYLOAD_LIMITS["camera"]
    assert payload_limit(KEYS.truth_depth()) == PAYLOAD_LIMITS["sim/depth"]
    assert payload_limit("mav/x/unknown/leaf") < PAYLOAD_LIMITS["camera"]
    # Every leaf the keyspace builds has its limit.
    for leaf in ("camera", "state", "depth", "decision", "heartbeat"):
        assert KEYS.leaf(getattr(KEYS, leaf)()) in PAYLOAD_LIMITS


def test_reassembly_limit_covers_every_key_and_is_the_routers() -> None:
    """Zenoh reassembles no message larger than our largest key's payload and attachment (not
    its 1 GiB default); the routers we ship (zenohd reads their files) say the same number."""
    assert max(PAYLOAD_LIMITS.values()) + ATTACHMENT_LIMIT <= REASSEMBLY_LIMIT
    conf = ZenohOptions(multicast=False).to_config()
    assert int(conf.get_json("transport/link/rx/max_message_size")) == REASSEMBLY_LIMIT
    for path in ("deploy/zenoh/router.json5", "deploy/zenoh-secure/router.json5"):
        text = (REPO / path).read_text()
        got = re.findall(r"max_message_size:\s*(\d+)", text)
        assert got == [str(REASSEMBLY_LIMIT)], (path, got)


def test_a_config_files_own_reassembly_limit_wins(tmp_path: Any) -> None:
    f = tmp_path / "z.json5"
    f.write_text("{ transport: { link: { rx: { max_message_size: 123456 } } } }")
    conf = ZenohOptions(multicast=False, config_file=f).to_config()
    assert int(conf.get_json("transport/link/rx/max_message_size")) == 123456


# ---------------------------------------------------------------- receiving side


def test_a_message_over_the_reassembly_limit_never_reaches_a_callback(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Dropped inside Zenoh before it is whole (no 1 GiB buffer for a hostile peer to fill); the
    link stays up: the small message after it arrives."""
    a, b = zenoh_pair
    sizes: list[int] = []
    sub = b.declare_subscriber(KEYS.camera(), lambda s: sizes.append(len(s.payload)))
    pub = reliable_publisher(a, KEYS.camera())
    assert wait_matching(pub, 5.0)
    pub.put(bytes(REASSEMBLY_LIMIT + (1 << 20)))
    pub.put(b"after")
    assert wait_until(lambda: 5 in sizes, 10.0), sizes
    time.sleep(0.2)
    assert sizes == [5]
    sub.undeclare()


def test_poison_on_a_real_subscription_is_counted_never_raised(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    a, b = zenoh_pair
    good: list[Any] = []
    inbox = MessageInbox(b, KEYS.cmd("pilot"), decode_command, lambda m, _s: good.append(m))
    drops = DropCounter("frames")
    frames: list[np.ndarray] = []

    def on_frame(s: zenoh.Sample) -> None:
        header = None if s.attachment is None else decode(s.attachment.to_bytes(), CameraHeader)
        frames.append(decode_jpeg(s.payload.to_bytes(), header))

    sub = b.declare_subscriber(KEYS.camera(), safe_callback(on_frame, drops))
    # BLOCK: every poison sample must really reach the receiver (the receiver is under test).
    cmd = reliable_publisher(a, KEYS.cmd("pilot"))
    cam = reliable_publisher(a, KEYS.camera())
    assert wait_matching(cmd, 5.0) and wait_matching(cam, 5.0)
    poison_cmds = [deep_command(), b'{"kind": "land", "seq": 18446744073709551616}', bytes(5_000_000),
                   np.random.default_rng(3).bytes(512)]  # fmt: skip
    for p in poison_cmds:
        cmd.put(p)
    tiny = encode_jpeg(np.zeros((16, 16, 3), np.uint8))
    cam.put(huge_sof_jpeg())
    cam.put(bytes(5_000_000))
    cam.put(tiny, attachment=DEEP)
    cam.put(tiny, attachment=b"{" + b" " * (ATTACHMENT_LIMIT + 1) + b"}")
    cam.put(huge_ihdr_png())
    cam.put(tiny, attachment=encode(CameraHeader(width=16, height=16)))
    cmd.put(encode(StopCmd(seq=1)))
    assert wait_until(lambda: len(good) == 1 and len(frames) == 1, 10.0), (inbox.drops.counts, drops.counts)
    assert wait_until(lambda: inbox.drops.total == len(poison_cmds) and drops.total == 5, 5.0)
    assert dict(inbox.drops.counts) == {"too_deep": 1, "out_of_range": 1, "too_large": 1, "malformed": 1}
    assert dict(drops.counts) == {
        "too_large": 2,  # the 16000x16000 claim and the 5 MB payload
        "too_deep": 1,
        "attachment_too_large": 1,
        "not_jpeg": 1,
    }
    assert "Traceback" not in caplog.text
    sub.undeclare()
    inbox.close()


def test_safe_callback_swallows_any_exception_once_logged(caplog: pytest.LogCaptureFixture) -> None:
    class FakeBytes:
        def __init__(self, n: int) -> None:
            self.n = n

        def __len__(self) -> int:
            return self.n

    class FakeSample:
        key_expr = KEYS.state()
        payload = FakeBytes(10)
        attachment = None

    drops = DropCounter("fake")

    def boom(_s: Any) -> None:
        raise RecursionError("deep")

    cb = safe_callback(boom, drops, prefix="state_")
    for _ in range(3):
        cb(FakeSample())  # type: ignore[arg-type]
    assert drops.counts == {"state_callback_error_RecursionError": 3}
    warned = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warned) == 1 and "RecursionError" in warned[0].getMessage()
    assert "Traceback" not in caplog.text
    FakeSample.payload = FakeBytes(PAYLOAD_LIMITS["state"] + 1)
    cb(FakeSample())  # type: ignore[arg-type]
    assert drops.counts["state_too_large"] == 1


# ---------------------------------------------------------------- the event sender


class HangingPublisher:
    """A publisher whose put blocks until released (a Zenoh put waiting on a frozen subscriber)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.got: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.entered.set()
        self.release.wait(30)
        self.got.append(payload)


def test_event_sender_never_blocks_the_caller() -> None:
    pub = HangingPublisher()
    sender = EventSender(pub, "test", maxlen=8)
    try:
        sender.send(b"first")
        assert pub.entered.wait(5)  # the sender thread is now stuck inside put
        t0 = time.perf_counter()
        for i in range(1000):
            sender.send(b"e%d" % i)
        elapsed = time.perf_counter() - t0
        assert elapsed < 0.5, elapsed  # 1000 sends while the publisher hangs
        # Full queue: the oldest went, the newest 8 wait.
        assert sender.dropped == 1000 - 8
        assert not sender.flush(0.05)
        pub.release.set()
        assert sender.flush(5.0)
        assert pub.got == [b"first"] + [b"e%d" % i for i in range(992, 1000)]
    finally:
        pub.release.set()
        sender.close(1.0)
    sender.send(b"after close")  # dropped, not raised
    assert sender.dropped == 1000 - 8 + 1


def test_event_sender_survives_a_failing_publisher() -> None:
    class Failing:
        def __init__(self) -> None:
            self.n = 0

        def put(self, payload: bytes) -> None:
            self.n += 1
            raise zenoh.ZError("session closed")

    pub = Failing()
    sender = EventSender(pub, "test")
    for _ in range(3):
        sender.send(b"x")
    assert sender.flush(5.0)
    assert sender.failed == 3 and pub.n == 3
    sender.close()


def test_declared_event_sender_delivers(zenoh_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    from shared.transport import declare_event_sender

    a, b = zenoh_pair
    got: list[Event] = []
    inbox = MessageInbox(b, KEYS.event("sim"), partial(decode, type_=Event), lambda m, _s: got.append(m))
    sender = declare_event_sender(a, KEYS.event("sim"))
    assert wait_matching(sender._pub, 5.0)  # type: ignore[arg-type]
    for i in range(1, 21):
        sender.send(encode(Event(code="info", text=f"n{i}", seq=i)))
    assert wait_until(lambda: len(got) == 20, 5.0)
    assert [e.seq for e in got] == list(range(1, 21))
    sender.close()
    inbox.close()
