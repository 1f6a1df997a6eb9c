from __future__ import annotations

from shared.messages import Freshness, MoveCmd, RcCmd, Sequencer

MS = 1_000_000


def test_fresh_command_accepted_then_replay_dropped() -> None:
    f = Freshness()
    seq = Sequencer()
    c = seq.stamp(RcCmd(fb=20, ttl_ms=200))
    assert f.check(c, arrival_ns=c.stamp_ns + 5 * MS) is None
    reason = f.check(c, arrival_ns=c.stamp_ns + 6 * MS)
    assert reason is not None and "replayed" in reason


def test_stale_ttl_dropped() -> None:
    f = Freshness()
    c = Sequencer().stamp(RcCmd(fb=20, ttl_ms=100))
    reason = f.check(c, arrival_ns=c.stamp_ns + 250 * MS)
    assert reason is not None and "stale" in reason and "250 ms" in reason


def test_seq_is_per_source() -> None:
    f = Freshness()
    p = Sequencer().stamp(MoveCmd(op="forward", cm=30))
    o = Sequencer().stamp(MoveCmd(op="back", cm=30, source="operator"))
    assert f.check(p, p.stamp_ns) is None
    assert f.check(o, o.stamp_ns) is None  # same seq number, other source
    older = MoveCmd(op="left", cm=30, seq=0, stamp_ns=p.stamp_ns)
    assert f.check(older, p.stamp_ns) is not None
    f.forget("pilot")
    assert f.check(older, p.stamp_ns) is None


def test_clock_skew_never_drops() -> None:
    f = Freshness()
    c = Sequencer().stamp(RcCmd(fb=20, ttl_ms=100))
    assert f.check(c, arrival_ns=c.stamp_ns - 10_000 * MS) is None
