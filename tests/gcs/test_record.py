"""Recording and replay over real Zenoh sessions with the real recorder and replayer processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from gcs.recording import Recorded, Recorder, read_recording, recording_info
from shared.keys import Keyspace
from shared.transport import wait_matching, wait_until
from tests.conftest import Procs, reliable_publisher, zenoh_flags

KEYS = Keyspace()


def _messages(n: int) -> list[tuple[str, bytes, str, bytes | None]]:
    """A mixed stream: camera frames with a JSON header attachment, state and event JSON."""
    out: list[tuple[str, bytes, str, bytes | None]] = []
    for i in range(n):
        if i % 3 == 0:
            head = json.dumps({"seq": i, "stamp_ns": i, "width": 4, "height": 3}).encode()
            out.append((KEYS.camera(), bytes([i % 256]) * (2000 + i), "image/jpeg", head))
        elif i % 3 == 1:
            out.append((KEYS.state(), json.dumps({"v": 1, "seq": i}).encode(), "application/json", None))
        else:
            out.append(
                (
                    KEYS.event("sim"),
                    json.dumps({"v": 2, "seq": i, "code": "error"}).encode(),
                    "application/json",
                    None,
                )
            )
    return out


def _publish(session: zenoh.Session, msgs: list[tuple[str, bytes, str, bytes | None]]) -> None:
    pubs: dict[str, zenoh.Publisher] = {}
    for key, payload, enc, att in msgs:
        if key not in pubs:
            pubs[key] = reliable_publisher(session, key)
            assert wait_matching(pubs[key], 15.0), f"no subscriber for {key}"
        pubs[key].put(payload, encoding=zenoh.Encoding(enc), attachment=att)
    for p in pubs.values():
        p.undeclare()


def _strip(r: Recorded) -> tuple[str, bytes, str, bytes | None]:
    return (r.key, r.payload, r.encoding.split(";")[0], r.attachment)


def test_file_round_trip_and_truncation(tmp_path: Path) -> None:
    msgs = _messages(60)
    path = tmp_path / "rec.mcap"
    with Recorder(path, {"keyspace": json.dumps({"base": KEYS.base})}, flush_s=0.0) as rec:
        for key, payload, enc, att in msgs:
            rec.add(key, payload, enc, att)
    got = [_strip(r) for r in read_recording(path)]
    assert got == msgs
    info = recording_info(path)
    assert info["complete"] and info["messages"] == 60 and info["counts"][KEYS.camera()] == 20
    # Any prefix of the file (a recorder killed at any byte) reads as a prefix of the messages.
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in range(100, len(data), max(1, len(data) // 23)):
        cut.write_bytes(data[:n])
        part = [_strip(r) for r in read_recording(cut)]
        assert part == msgs[: len(part)]


def test_not_mcap(tmp_path: Path) -> None:
    from gcs.recording import RecordingError

    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError):
        list(read_recording(bad))


def _start_recorder(procs: Procs, endpoint: str, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    return procs.start(
        "-m",
        "gcs",
        "record",
        "--out",
        str(out),
        "--no-progress",
        *zenoh_flags(endpoint, False),
        *extra,
        name="record",
    )


def test_record_then_replay_same_messages_same_order(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    out = tmp_path / "flight.mcap"
    rec = _start_recorder(procs, zenoh_endpoint, out)
    msgs = _messages(90)
    _publish(hub, msgs)
    # Wait until the recorder has written everything (chunks are flushed every 0.5 s).
    assert wait_until(
        lambda: out.is_file() and sum(1 for _ in read_recording(out)) == len(msgs), 30.0, 0.1
    ), Procs.output(rec)
    rec.send_signal(signal.SIGINT)
    assert Procs.wait_exit(rec, 20) == 0, Procs.output(rec)
    info = recording_info(out)
    assert info["complete"] and info["messages"] == len(msgs)
    assert [_strip(r) for r in read_recording(out)] == msgs

    # Replay: the same messages, in the same order, with their attachments and encodings.
    got: list[tuple[str, bytes, str, bytes | None]] = []
    sub = hub.declare_subscriber(
        KEYS.all(),
        lambda s: got.append(
            (
                str(s.key_expr),
                s.payload.to_bytes(),
                str(s.encoding).split(";")[0],
                None if s.attachment is None else s.attachment.to_bytes(),
            )
        ),
    )
    t0 = time.monotonic()
    rep = procs.start(
        "-m",
        "gcs",
        "replay",
        str(out),
        "--speed",
        "4",
        "--no-progress",
        "--wait-subscribers",
        "15",
        *zenoh_flags(zenoh_endpoint, False),
        name="replay",
    )
    assert Procs.wait_exit(rep, 60) == 0, Procs.output(rep)
    assert wait_until(lambda: len(got) >= len(msgs), 15.0)
    sub.undeclare()
    assert got == msgs
    # The recorded span, at 4x, paced the replay (it did not dump everything at once).
    assert time.monotonic() - t0 >= info["span_s"] / 4 * 0.8


def test_replay_skips_commands_unless_asked(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    path = tmp_path / "cmds.mcap"
    with Recorder(path, {"keyspace": json.dumps({"base": KEYS.base})}) as r:
        # A version-1 recording's single cmd key and this version's cmd/<source>: neither replays.
        r.add(f"{KEYS.base}/cmd", b'{"kind": "takeoff"}', "application/json")
        r.add(KEYS.cmd("pilot"), b'{"kind": "takeoff"}', "application/json")
        r.add(KEYS.heartbeat(), b'{"v": 1}', "application/json")
        r.add(KEYS.camera(), b"\xff\xd8jpeg", "image/jpeg", b"{}")
    got: list[str] = []
    sub = hub.declare_subscriber(KEYS.all(), lambda s: got.append(str(s.key_expr)))
    rep = procs.start(
        "-m",
        "gcs",
        "replay",
        str(path),
        "--speed",
        "0",
        "--no-progress",
        *zenoh_flags(zenoh_endpoint, False),
        name="replay",
    )
    assert Procs.wait_exit(rep, 60) == 0, Procs.output(rep)
    assert wait_until(lambda: KEYS.camera() in got, 10.0)
    assert not [k for k in got if "/cmd" in k] and KEYS.heartbeat() not in got
    # To another vehicle id, with commands: keys are remapped.
    other = Keyspace("mav7")
    got2: list[str] = []
    sub2 = hub.declare_subscriber(other.all(), lambda s: got2.append(str(s.key_expr)))
    rep = procs.start(
        "-m",
        "gcs",
        "replay",
        str(path),
        "--speed",
        "0",
        "--include-commands",
        "--vehicle",
        "mav7",
        "--no-progress",
        *zenoh_flags(zenoh_endpoint, False),
        name="replay",
    )
    assert Procs.wait_exit(rep, 60) == 0, Procs.output(rep)
    assert wait_until(lambda: len(got2) >= 4, 10.0), got2
    assert got2 == [f"{other.base}/cmd", other.cmd("pilot"), other.heartbeat(), other.camera()]
    sub.undeclare()
    sub2.undeclare()


def test_killed_recorder_leaves_a_readable_file(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    out = tmp_path / "killed.mcap"
    rec = _start_recorder(procs, zenoh_endpoint, out, "--flush-s", "0.2")
    msgs = _messages(60)
    _publish(hub, msgs)
    assert wait_until(
        lambda: out.is_file() and sum(1 for _ in read_recording(out)) == len(msgs), 30.0, 0.1
    ), Procs.output(rec)
    rec.send_signal(signal.SIGKILL)
    rec.wait(10)
    info = recording_info(out)
    assert not info["complete"]
    assert [_strip(r) for r in read_recording(out)] == msgs


def test_recorder_stops_at_size_cap_and_duration(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    capped = tmp_path / "capped.mcap"
    rec = _start_recorder(procs, zenoh_endpoint, capped, "--max-mb", "0.02", "--flush-s", "0.05")
    pub = reliable_publisher(hub, KEYS.camera())
    assert wait_matching(pub, 15.0)
    payload = bytes(range(256)) * 40  # ~10 KB, incompressible enough

    def put_until_exit() -> bool:
        pub.put(os.urandom(len(payload)))
        return rec.poll() is not None

    assert wait_until(put_until_exit, 30.0, 0.02), Procs.output(rec)
    assert rec.returncode == 0 and "size cap" in Procs.output(rec)
    assert recording_info(capped)["complete"]
    pub.undeclare()
    timed = _start_recorder(procs, zenoh_endpoint, tmp_path / "timed.mcap", "--duration", "1")
    assert Procs.wait_exit(timed, 30) == 0, Procs.output(timed)
    assert "duration" in Procs.output(timed)


def _started(out: Path) -> bool:
    return out.is_file() and out.stat().st_size > 0


def test_sigint_at_random_moments_always_ends_with_a_complete_file(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    """The recorder used to hang after SIGINT (1 in 7 tries): a signal landing in a timed queue wait."""
    import functools
    import random
    import threading

    pub = hub.declare_publisher(KEYS.state())
    stop = threading.Event()

    def stream() -> None:
        while not stop.wait(0.005):  # ~200 messages/s while the recorders start and stop
            pub.put(b'{"v":1}')

    t = threading.Thread(target=stream, daemon=True)
    t.start()
    rng = random.Random(7)
    try:
        for i in range(6):
            out = tmp_path / f"r{i}.mcap"
            rec = _start_recorder(procs, zenoh_endpoint, out)
            assert wait_until(functools.partial(_started, out), 30.0, 0.05), Procs.output(rec)
            time.sleep(rng.uniform(0.0, 1.0))
            rec.send_signal(signal.SIGINT)
            assert Procs.wait_exit(rec, 15) == 0, Procs.output(rec)
            assert recording_info(out)["complete"], f"try {i}: the file was not finished"
    finally:
        stop.set()
        t.join(2)
        pub.undeclare()
