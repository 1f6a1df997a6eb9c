"""``python -m sim`` as a real process, seen and commanded from a real Zenoh session."""

from __future__ import annotations

import signal
import threading
from typing import Any

import numpy as np
import zenoh

from shared.camera import decode_jpeg
from shared.keys import Keyspace
from shared.messages import (
    CameraHeader,
    Event,
    LandCmd,
    MoveCmd,
    ReleaseCmd,
    Sequencer,
    State,
    TakeoffCmd,
    decode,
    encode,
)
from shared.transport import Presence, attachment_json, wait_matching, wait_until
from tests.conftest import Procs, zenoh_flags


class Seen:
    """Everything the simulator published, collected from Zenoh callback threads."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        self.lock = threading.Lock()
        self.frames: list[tuple[np.ndarray, CameraHeader]] = []
        self.states: list[State] = []
        self.events: list[Event] = []
        self.depth: list[tuple[bytes, dict[str, Any]]] = []
        self.subs = [
            session.declare_subscriber(keys.camera(), self._camera),
            session.declare_subscriber(
                keys.state(), lambda s: self._add(self.states, decode(s.payload.to_bytes(), State))
            ),
            session.declare_subscriber(
                keys.event(), lambda s: self._add(self.events, decode(s.payload.to_bytes(), Event))
            ),
            session.declare_subscriber(
                keys.truth_depth(),
                lambda s: self._add(self.depth, (s.payload.to_bytes(), attachment_json(s))),
            ),
        ]

    def _add(self, where: list[Any], item: Any) -> None:
        with self.lock:
            where.append(item)

    def _camera(self, s: zenoh.Sample) -> None:
        att = s.attachment
        assert att is not None
        header = decode(att.to_bytes(), CameraHeader)
        self._add(self.frames, (decode_jpeg(s.payload.to_bytes(), header), header))

    def event(self, kind: str, text: str = "") -> bool:
        with self.lock:
            return any(e.kind == kind and text in e.reason for e in self.events)

    def last_state(self) -> State:
        with self.lock:
            return self.states[-1]


def test_sim_node_end_to_end(hub: zenoh.Session, zenoh_endpoint: str, procs: Procs) -> None:
    keys = Keyspace(vehicle="simtest")
    seen = Seen(hub, keys)
    alive = Presence(hub, keys.alive_any())
    p = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "160x120", "--rate", "10",
        "--publish-depth", "--vehicle", "simtest", *zenoh_flags(zenoh_endpoint, listen=False), name="sim",
    )  # fmt: skip
    assert alive.wait_for(lambda a: keys.alive("sim") in a, 30), Procs.output(p)
    assert wait_until(lambda: len(seen.frames) >= 2 and len(seen.states) >= 5 and len(seen.depth) >= 1, 30), (
        Procs.output(p)
    )

    # Frames decode at the configured size; the depth matches them; state has the sim's fields.
    img, header = seen.frames[-1]
    assert img.shape == (120, 160, 3) and (header.width, header.height) == (160, 120) and img.std() > 3
    payload, meta = seen.depth[-1]
    assert meta["dtype"] == "float16" and (meta["width"], meta["height"]) == (160, 120)
    depth = np.frombuffer(payload, "<f2").reshape(meta["height"], meta["width"])
    assert 0.05 < float(depth.min()) < float(depth.max()) < 100
    st = seen.last_state()
    assert st.flying is False and st.pose_m is not None and st.collided is False and st.battery_pct > 90

    pub = hub.declare_publisher(keys.cmd())
    assert wait_matching(pub, 10)
    seq = Sequencer()
    # Refusal on the ground, then take-off: events say so, and the state shows it.
    pub.put(encode(seq.stamp(MoveCmd(op="forward", cm=50))))
    assert wait_until(lambda: seen.event("rejected", "Not flying"), 10), Procs.output(p)
    pub.put(encode(seq.stamp(TakeoffCmd())))
    assert wait_until(lambda: seen.event("takeoff") and seen.last_state().flying, 15), Procs.output(p)
    before = seen.last_state().pose_m
    assert before is not None
    pub.put(encode(seq.stamp(MoveCmd(op="forward", cm=50))))
    assert wait_until(lambda: seen.event("info", "ok forward 50"), 15), Procs.output(p)

    def moved() -> float:
        now = seen.last_state().pose_m
        assert now is not None and before is not None
        return float(np.hypot(now[0] - before[0], now[1] - before[1]))

    assert wait_until(lambda: abs(moved() - 0.5) < 0.02, 5), moved()

    # Garbage of every kind: an event each, and the simulator keeps going.
    pub.put(b"\xff not json")
    pub.put(b'{"kind": "move", "op": "forward", "cm": 900}')
    pub.put(b'{"kind": "teleport"}')
    old = seq.stamp(MoveCmd(op="cw", deg=10))
    old.seq = 1  # replayed: not newer than what was applied
    pub.put(encode(old))
    assert wait_until(lambda: seen.event("rejected", "not valid JSON"), 10)
    assert wait_until(lambda: seen.event("rejected", "500"), 10)  # cm out of range 20..500
    assert wait_until(lambda: seen.event("rejected", "replayed"), 10)
    assert wait_until(lambda: sum(e.kind == "rejected" for e in list(seen.events)) >= 5, 10)

    # An operator command latches the pilot out until the operator releases it.
    pub.put(encode(seq.stamp(MoveCmd(op="cw", deg=30, source="operator"))))
    pub.put(encode(seq.stamp(LandCmd())))
    assert wait_until(lambda: seen.event("rejected", "pilot locked out"), 10)
    pub.put(encode(seq.stamp(ReleaseCmd(source="operator"))))
    assert wait_until(lambda: seen.event("info", "released"), 10)
    n_states = len(seen.states)
    assert wait_until(lambda: len(seen.states) > n_states + 3, 5)
    assert p.poll() is None, Procs.output(p)

    # Clean exit on SIGTERM, liveliness gone.
    p.send_signal(signal.SIGTERM)
    assert p.wait(15) == 0, Procs.output(p)
    assert alive.wait_for(lambda a: keys.alive("sim") not in a, 10)
    assert "sim stopped" in Procs.output(p)
    for s in seen.subs:
        s.undeclare()
    alive.close()


def test_sim_node_no_realtime_runs_fast(hub: zenoh.Session, zenoh_endpoint: str, procs: Procs) -> None:
    keys = Keyspace(vehicle="fast")
    seen = Seen(hub, keys)
    p = procs.start(
        "-m", "sim", "--arena", "hallway", "--no-realtime", "--rate", "1", "--camera-size", "64x48",
        "--vehicle", "fast", *zenoh_flags(zenoh_endpoint, listen=False), name="sim",
    )  # fmt: skip
    assert wait_until(lambda: len(seen.states) >= 2, 30), Procs.output(p)
    t0, s0 = seen.states[0].stamp_ns, seen.states[0].seq
    assert wait_until(lambda: len(seen.states) >= 200, 30)
    s = seen.last_state()
    # State is 20 Hz of simulated time: far more than 20 per wall-clock second here.
    rate = (s.seq - s0) / ((s.stamp_ns - t0) / 1e9)
    assert rate > 40, rate
    p.send_signal(signal.SIGINT)
    assert p.wait(15) == 0
    for sub in seen.subs:
        sub.undeclare()
