"""``python -m sim`` as a real process against poison and against a frozen subscriber: it keeps
running, counts what it drops, logs no traceback, and its failsafe is not delayed."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from shared.keys import Keyspace
from shared.messages import Event, MessageError, Sequencer, State, TakeoffCmd, decode, encode
from shared.transport import Presence, wait_matching, wait_until
from tests.conftest import Procs, reliable_publisher, zenoh_flags


class Arrivals:
    """States and events of one vehicle with their arrival times on this machine (monotonic)."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        self.lock = threading.Lock()
        self.states: list[tuple[float, State]] = []
        self.events: list[tuple[float, Event]] = []
        self.subs = [
            session.declare_subscriber(keys.state(), self._state),
            session.declare_subscriber(keys.event_any(), self._event),
        ]

    def _state(self, s: zenoh.Sample) -> None:
        st = decode(s.payload.to_bytes(), State)
        with self.lock:
            self.states.append((time.monotonic(), st))

    def _event(self, s: zenoh.Sample) -> None:
        try:
            ev = decode(s.payload.to_bytes(), Event)
        except MessageError:
            return
        with self.lock:
            self.events.append((time.monotonic(), ev))

    def event_after(self, t: float, code: str, cause: str | None = None) -> float | None:
        with self.lock:
            hits = (at for at, e in self.events if at >= t and e.code == code and cause in (None, e.cause))
            return next(hits, None)

    def speed(self) -> float:
        with self.lock:
            return max(abs(v) for v in self.states[-1][1].vel_cm_s) if self.states else 0.0

    def states_between(self, t0: float, t1: float) -> int:
        with self.lock:
            return sum(t0 <= at < t1 for at, _ in self.states)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_sim_survives_poison_on_every_key_it_reads(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace(vehicle="poison")
    seen = Arrivals(hub, keys)
    alive = Presence(hub, keys.alive_any())
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "64x48", "--rate", "2",
        "--vehicle", "poison", *zenoh_flags(zenoh_endpoint, listen=False), name="sim",
    )  # fmt: skip
    assert alive.wait_for(lambda a: keys.alive("sim") in a, 30), Procs.output(sim)
    # BLOCK: the poison must reach the simulator (it, not the transport, is under test).
    cmd = reliable_publisher(hub, keys.cmd("pilot"))
    hb = reliable_publisher(hub, keys.heartbeat())
    assert wait_matching(cmd, 10) and wait_matching(hb, 10)
    rng = np.random.default_rng(5)
    poison = [
        b'{"kind": "land", "x": ' + b"[" * 1000 + b"]" * 1000 + b"}",
        b"[" * 3000,
        b'{"kind": "land", "seq": 18446744073709551616}',
        b'{"kind": "move", "op": "cw", "deg": 1' + b"0" * 1000 + b"}",
        bytes(5_000_000),
    ]
    baseline = rss_mb(sim.pid)
    peaks = []
    for _flood in range(3):
        for _ in range(20):
            for p in [*poison, rng.bytes(int(rng.integers(1, 3000)))]:
                cmd.put(p)
                hb.put(p)
        # The simulation thread takes 64 commands a 20 ms step: a second is plenty to handle it.
        t_flood = time.monotonic()

        def state_a_second_later(t: float = t_flood) -> bool:
            return seen.states_between(t + 1.0, t + 9.0) > 0

        assert wait_until(state_a_second_later, 10)
        peaks.append(rss_mb(sim.pid))
    # Commands still work after the floods.
    cmd.put(encode(Sequencer(start=int(time.time() * 1e6)).stamp(TakeoffCmd())))
    assert wait_until(lambda: seen.event_after(0, "took_off") is not None, 30), Procs.output(sim)[-3000:]
    n_states = len(seen.states)
    assert wait_until(lambda: len(seen.states) > n_states + 5, 10)  # still publishing
    assert sim.poll() is None, Procs.output(sim)[-3000:]
    assert any(e.code == "refused" and e.cause == "too_deep" for _, e in seen.events), [
        e.text for _, e in seen.events
    ]
    out = Procs.output(sim)
    assert "Traceback" not in out and "RecursionError" not in out, out[-3000:]
    # Oversized payloads are dropped before they are copied: memory does not follow the flood.
    assert max(peaks) - baseline < 150, (baseline, peaks)
    assert peaks[-1] - peaks[0] < 30, peaks
    os.kill(sim.pid, signal.SIGTERM)
    assert Procs.wait_exit(sim, 15) == 0, Procs.output(sim)[-3000:]
    assert "dropped commands" in Procs.output(sim)
    seen.close()
    alive.close()


#: A pilot in its own process (killed with SIGKILL by the test), as in test_node.py: liveliness,
#: 10 Hz heartbeats, take-off, then a slow forward rc with a long ttl (only the simulator's
#: pilot-loss rule can stop it).
PILOT_CHILD = """
import sys, time
from shared.keys import Keyspace
from shared.messages import Heartbeat, RcCmd, Sequencer, TakeoffCmd, encode
from shared.transport import ZenohOptions, declare_alive, open_session, wait_matching
from tests.conftest import reliable_publisher
endpoint, vehicle = sys.argv[1:3]
s = open_session(ZenohOptions(connect=[endpoint], multicast=False))
keys = Keyspace(vehicle=vehicle)
token = declare_alive(s, keys, "pilot")
hb, cmd = reliable_publisher(s, keys.heartbeat()), reliable_publisher(s, keys.cmd("pilot"))
assert wait_matching(cmd, 30)
seq, hb_seq = Sequencer(), Sequencer()
cmd.put(encode(seq.stamp(TakeoffCmd())))
print("pilot up", flush=True)
n = 0
while True:
    hb.put(encode(hb_seq.stamp(Heartbeat())))
    if n % 3 == 0:
        cmd.put(encode(seq.stamp(RcCmd(fb=15, ttl_ms=1000))))
    n += 1
    time.sleep(0.1)
"""


def test_frozen_recorder_does_not_delay_the_sim_failsafe(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    """A ``gcs record`` stopped with SIGSTOP (a laptop asleep) while the simulator streams
    ~5 MB/s of truth depth: the pilot is killed, and the hover still comes at 1 s, with state
    still flowing to a healthy subscriber (this test's session)."""
    keys = Keyspace(vehicle="frozen")
    seen = Arrivals(hub, keys)
    alive = Presence(hub, keys.alive_any())
    flags = zenoh_flags(zenoh_endpoint, listen=False)
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "320x240", "--rate", "15",
        "--publish-depth", "--depth-dtype", "float32", "--vehicle", "frozen", *flags, name="sim",
    )  # fmt: skip
    assert alive.wait_for(lambda a: keys.alive("sim") in a, 30), Procs.output(sim)
    rec = procs.start(
        "-m", "gcs", "record", "--out", str(tmp_path / "r.mcap"), "--no-progress", "--vehicle", "frozen",
        *flags, name="record",
    )  # fmt: skip
    assert alive.wait_for(lambda a: keys.alive("gcs") in a, 30), Procs.output(rec)
    pilot = procs.start("-c", PILOT_CHILD, zenoh_endpoint, "frozen", name="pilot")
    assert wait_until(lambda: seen.event_after(0, "took_off") is not None and seen.speed() > 8, 60), (
        Procs.output(pilot) + Procs.output(sim)[-2000:]
    )
    assert wait_until(lambda: (tmp_path / "r.mcap").stat().st_size > 1_000_000, 30), Procs.output(rec)
    t_stop = time.monotonic()
    before = seen.states_between(t_stop - 3.0, t_stop) / 3.0
    rec.send_signal(signal.SIGSTOP)
    try:
        # Long enough for the recorder's socket buffers to fill: from here the simulator's puts
        # towards it find a full queue.
        time.sleep(6.0)
        t_cut = time.monotonic()
        pilot.send_signal(signal.SIGKILL)
        pilot.wait(10)
        assert wait_until(lambda: seen.event_after(t_cut, "hover", "pilot_lost") is not None, 8.0), (
            Procs.output(sim)[-2000:]
        )
        hover_s = seen.event_after(t_cut, "hover", "pilot_lost")
        assert hover_s is not None
        hover_s -= t_cut
        stopped = wait_until(lambda: seen.speed() < 2, 8.0)
        stopped_s = time.monotonic() - t_cut
        time.sleep(max(0.0, t_cut + 3.0 - time.monotonic()))
        # State kept flowing to us while the recorder was frozen (20 Hz nominal).
        rate = seen.states_between(t_cut, t_cut + 3.0) / 3.0
        logging.getLogger(__name__).warning(
            f"hover event {hover_s:.2f} s after the kill, seen still at {stopped_s:.2f} s, "
            f"state {rate:.1f} Hz (before the freeze {before:.1f} Hz)"
        )
        assert hover_s < 1.5, hover_s
        assert stopped and stopped_s < 3.0, stopped_s
        # The bar leaves room for a loaded 2-core machine (the old blocking events gave ~4 Hz).
        assert rate >= 0.7 * before, (rate, before)
        assert sim.poll() is None
    finally:
        rec.send_signal(signal.SIGCONT)
    seen.close()
    alive.close()
