"""The one command gate (source = key, freshness, seq per session, the operator latch), the
per-source lanes, the Tello's error replies as causes, and the one rate limit."""

from __future__ import annotations

import time

import pytest

from shared.arbiter import CommandGate, CommandLanes, lane_of
from shared.events import CAUSES, EVENT_CODES, Note, RateLimit, tello_cause
from shared.messages import (
    EmergencyCmd,
    Event,
    LandCmd,
    MoveCmd,
    RcCmd,
    ReleaseCmd,
    StopCmd,
    decode,
    encode,
    event_of,
)

NOW = 1_000_000_000_000


def _cmd(cls: type, seq: int, session: str = "s1", **kw: object) -> object:
    return cls(seq=seq, session=session, stamp_ns=NOW, **kw)


def test_source_field_must_match_the_key() -> None:
    gate = CommandGate()
    a = gate.admit(StopCmd(seq=1, source="operator"), "pilot", NOW)
    assert not a.ok and a.cause == "wrong_source"
    assert gate.admit(StopCmd(seq=1, source="pilot"), "pilot", NOW).ok
    assert gate.admit(StopCmd(seq=2), "pilot", NOW).ok  # no field: the key says it
    assert gate.admit(StopCmd(seq=3), "hacker", NOW).cause == "unknown_source"


def test_seq_belongs_to_the_session_a_stale_high_seq_locks_nobody_out() -> None:
    gate = CommandGate()
    # A forger's (or the previous run's) huge seq in its own session...
    first = gate.admit(StopCmd(seq=10**15, session="old"), "pilot", NOW)
    assert first.ok and [n.code for n in first.notes] == ["sender_session"]
    # ...does not lock out a new session counting from 1,
    assert gate.admit(StopCmd(seq=1, session="new"), "pilot", NOW).ok
    assert gate.admit(StopCmd(seq=2, session="new"), "pilot", NOW).ok
    # but a replay within a session is dropped.
    again = gate.admit(StopCmd(seq=2, session="new"), "pilot", NOW)
    assert not again.ok and again.cause == "replayed"
    assert not gate.admit(StopCmd(seq=10**15, session="old"), "pilot", NOW).ok


def test_stale_by_ttl_and_skew_never_drops() -> None:
    gate = CommandGate()
    old = MoveCmd(seq=1, op="forward", cm=50, ttl_ms=100, stamp_ns=NOW - 500_000_000)
    assert gate.admit(old, "pilot", NOW).cause == "stale"
    assert gate.admit(RcCmd(seq=2, ttl_ms=300, stamp_ns=NOW - 2_000_000_000), "pilot", NOW).cause == "stale"
    future = MoveCmd(seq=3, op="forward", cm=50, ttl_ms=100, stamp_ns=NOW + 5_000_000_000)  # 5 s ahead
    assert gate.admit(future, "pilot", NOW).ok


def test_safety_commands_are_never_stale_a_clock_behind_cannot_keep_a_vehicle_flying() -> None:
    gate = CommandGate()
    behind = NOW - 4_000_000_000  # the sender's clock 4 s behind, more than any ttl
    for i, cls in enumerate((StopCmd, LandCmd, EmergencyCmd), start=1):
        a = gate.admit(cls(seq=i, ttl_ms=3000, stamp_ns=behind), "operator", NOW)
        assert a.ok, (cls.KIND, a.cause)


def test_operator_latch_release_and_emergency_from_anyone() -> None:
    gate = CommandGate()
    assert gate.admit(StopCmd(seq=1), "pilot", NOW).ok
    took = gate.admit(StopCmd(seq=1, session="op"), "operator", NOW)
    assert took.ok and "operator_latched" in [n.code for n in took.notes] and gate.operator_latched
    locked = gate.admit(MoveCmd(seq=2, op="forward", cm=50), "pilot", NOW)
    assert not locked.ok and locked.cause == "latched"
    assert gate.admit(EmergencyCmd(seq=3), "pilot", NOW).ok  # anyone may cut the motors
    bad = gate.admit(ReleaseCmd(seq=4), "pilot", NOW)
    assert not bad.ok and bad.cause == "not_operator" and gate.operator_latched
    rel = gate.admit(ReleaseCmd(seq=2, session="op"), "operator", NOW)
    assert rel.ok and rel.released and [n.code for n in rel.notes] == ["operator_released"]
    assert gate.admit(MoveCmd(seq=5, op="forward", cm=50), "pilot", NOW).ok
    # A release without a latch releases nothing (the pilot-loss count is not restarted).
    assert not gate.admit(ReleaseCmd(seq=3, session="op"), "operator", NOW).released


def test_lanes_pop_by_priority_and_a_flood_displaces_only_its_own() -> None:
    lanes: CommandLanes[str] = CommandLanes(per_lane=4)
    assert lane_of(EmergencyCmd(), "pilot") == "emergency"
    assert lane_of(LandCmd(), "operator") == "operator" and lane_of(LandCmd(), "pilot") == "pilot"
    lanes.put("pilot", "p-valid")
    for i in range(100):
        lanes.put("operator", f"o{i}")
    assert lanes.dropped["operator"] == 96 and lanes.dropped["pilot"] == 0
    lanes.put("emergency", "e")
    got = [lanes.pop() for _ in range(len(lanes))]
    assert got == ["e", "o96", "o97", "o98", "o99", "p-valid"] and lanes.pop() is None


@pytest.mark.parametrize(
    ("reply", "cause"),
    [
        ("error Not joystick", "not_joystick"),
        ("error No valid imu", "no_valid_imu"),
        ("error busy", "busy"),
        ("error Not flying", "not_flying"),
        ("error Motor stop", "motor_stop"),
        ("error", "vehicle_error"),
        ("something new", "vehicle_error"),
    ],
)
def test_tello_error_replies_map_to_causes(reply: str, cause: str) -> None:
    assert tello_cause(reply) == cause and cause in CAUSES


def test_event_names_the_command_it_answers_and_round_trips() -> None:
    cmd = MoveCmd(op="forward", cm=50, seq=7, session="abc", source="pilot")
    ev = event_of(Note("completed", "ok forward 50"), "sim", cmd)
    back = decode(encode(ev), Event)
    assert back.answers(cmd, "pilot") and back.code in EVENT_CODES and back.v == 2
    other = MoveCmd(op="forward", cm=50, seq=7, session="xyz")
    assert not back.answers(other, "pilot")
    assert not back.answers(RcCmd(seq=7, session="abc"), "pilot")  # same seq, another kind


def test_an_internal_command_is_answered_to_nobody() -> None:
    # A failsafe's own stop (no source) must not read as the answer to a pilot's stop of that seq.
    internal = StopCmd(seq=7, session="abc")
    ev = event_of(Note("completed", "ok stop"), "edge", internal)
    assert (ev.cmd_source, ev.cmd_seq, ev.cmd_kind) == (None, None, None)
    assert not ev.answers(StopCmd(seq=7, session="abc", source="pilot"), "pilot")


def test_rate_limit_is_a_token_bucket() -> None:
    rl = RateLimit(5.0)
    t0 = time.monotonic()
    assert sum(rl.allow(t0) for _ in range(20)) == 5 and rl.suppressed == 15
    assert sum(rl.allow(t0 + 1.0) for _ in range(20)) == 5
