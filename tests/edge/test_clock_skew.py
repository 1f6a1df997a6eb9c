"""A sender whose clock is 2 s off (ahead or behind) never triggers nor suppresses a safety decision:
the edge's failsafes run on its own monotonic clock from arrival, never on a sender's stamp.

Heartbeats go over Zenoh with ``stamp_ns`` 2 s off; commands are handed to the edge's own entry
point (:meth:`edge.relay.Edge.handle`, as its Zenoh callback does) with the sender's Zenoh timestamp
2 s off, which is what a skewed host's HLC would carry."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from shared.messages import Heartbeat, LandCmd, RcCmd, Sequencer, encode, now_ns
from shared.transport import wait_until
from tests.conftest import reliable_publisher
from tests.edge.conftest import Rig


class SkewedBeats:
    """Pilot heartbeats at 10 Hz stamped ``skew_ns`` off this host's clock."""

    def __init__(self, rig: Rig, skew_ns: int) -> None:
        self._pub = reliable_publisher(rig.pilot.session, rig.keys.heartbeat())
        self._skew = skew_ns
        self._stop = threading.Event()
        self.last_sent_ns = 0
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        seq = Sequencer()
        while not self._stop.wait(0.1):
            hb = seq.stamp(Heartbeat())
            hb.stamp_ns += self._skew
            self._pub.put(encode(hb))
            self.last_sent_ns = now_ns()

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(1.0)
        return self.last_sent_ns


@pytest.mark.timeout(60)
@pytest.mark.parametrize("skew_s", [2.0, -2.0])
def test_a_skewed_sender_neither_triggers_nor_suppresses_a_failsafe(rig_factory: Any, skew_s: float) -> None:
    skew = int(skew_s * 1e9)
    rig: Rig = rig_factory(pilot_hover_s=1.0, pilot_land_s=5.0)
    p, edge = rig.pilot, rig.edge
    p.alive()
    beats = SkewedBeats(rig, skew)
    try:
        rig.fly()
        # Skewed heartbeats are heartbeats: no pilot-loss hover while they arrive.
        t0 = now_ns()
        time.sleep(2.0)
        assert p.event_since(t0, "hover") is None, "a skewed heartbeat was not counted as one"
        # An rc's dead-man time runs from its arrival: hover ttl after arrival, whatever its stamp.
        # Behind by 2 s, a 500 ms rc is stale on arrival and refused (nothing moves: no decision).
        seq = Sequencer(1000)
        rc = seq.stamp(RcCmd(yaw=40, ttl_ms=500))
        rc.session = "skewed"
        arrival = now_ns()
        edge.handle(rc, "pilot", arrival, arrival + skew)
        if skew > 0:
            hover = p.wait_event("hover", "rc ttl", 3.0, since_ns=arrival, cause="rc_ttl")
            ttl_s = (hover.stamp_ns - arrival) / 1e9
            assert 0.45 <= ttl_s <= 0.9, f"rc ttl hover {ttl_s:.2f} s after arrival (ttl 0.5 s)"
        else:
            assert p.wait_answer(rc, "refused", 3.0).cause == "stale"
        # The pilot goes silent: hover 1 s after its last heartbeat arrived (not 1 s after its stamp,
        # which would be 3 s or at once).
        last = beats.stop()
        hover = p.wait_event("hover", "", 4.0, since_ns=last, cause="pilot_lost")
        gap_s = (hover.stamp_ns - last) / 1e9
        assert 0.9 <= gap_s <= 1.6, f"pilot-loss hover {gap_s:.2f} s after the last heartbeat"
        # A land from the skewed host is obeyed (the console's commands carry ttl 3 s > 2 s skew).
        land = seq.stamp(LandCmd(ttl_ms=3000))
        land.session = "skewed"
        arrival = now_ns()
        edge.handle(land, "pilot", arrival, arrival + skew)
        p.wait_answer(land, "completed", 10.0)
        assert wait_until(lambda: not rig.vehicle.flying, 5.0)
    finally:
        beats.stop()
