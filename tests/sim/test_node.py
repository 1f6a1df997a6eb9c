"""``python -m sim`` as a real process, seen and commanded from a real Zenoh session."""

from __future__ import annotations

import signal
import threading
import time
from typing import Any

import numpy as np
import zenoh

from shared.camera import decode_jpeg
from shared.keys import Keyspace, payload_limit
from shared.messages import (
    ArenaOutline,
    CameraHeader,
    Event,
    Heartbeat,
    LandCmd,
    MoveCmd,
    ReleaseCmd,
    Sequencer,
    State,
    StopCmd,
    TakeoffCmd,
    decode,
    encode,
    now_ns,
)
from shared.transport import Newest, Presence, attachment_json, declare_alive, wait_matching, wait_until
from tests.conftest import Procs, reliable_publisher, zenoh_flags


class Seen:
    """Everything the simulator published, collected from Zenoh callback threads."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        self.lock = threading.Lock()
        self.frames: list[tuple[np.ndarray, CameraHeader]] = []
        self.states: list[State] = []
        self.events: list[Event] = []
        self.depth: list[tuple[bytes, dict[str, Any]]] = []
        #: (frame seq, seq of the newest depth received when that frame arrived)
        self.pairs: list[tuple[int, int | None]] = []
        # Camera and depth callbacks run on Zenoh's receive thread (indirect=False), in the order the
        # samples came off the wire. With the default (indirect=True) each subscriber gets its own
        # Python thread, so a frame's callback can run before its depth's although the depth was
        # published and received first: that, not the simulator, was the off-by-one pairing seen
        # under load (about 1 run in 3 with a second busy process, ~30 frames in 400 reordered).
        self.subs = [
            session.declare_subscriber(keys.camera(), zenoh.handlers.Callback(self._camera, indirect=False)),
            session.declare_subscriber(
                keys.state(), lambda s: self._add(self.states, decode(s.payload.to_bytes(), State))
            ),
            session.declare_subscriber(
                keys.event_any(), lambda s: self._add(self.events, decode(s.payload.to_bytes(), Event))
            ),
            session.declare_subscriber(
                keys.truth_depth(),
                zenoh.handlers.Callback(self._depth, indirect=False),
            ),
        ]

    def _add(self, where: list[Any], item: Any) -> None:
        with self.lock:
            where.append(item)

    def _depth(self, s: zenoh.Sample) -> None:
        self._add(self.depth, (s.payload.to_bytes(), attachment_json(s)))

    def _camera(self, s: zenoh.Sample) -> None:
        att = s.attachment
        assert att is not None
        header = decode(att.to_bytes(), CameraHeader)
        with self.lock:
            newest = self.depth[-1][1]["seq"] if self.depth else None
            self.pairs.append((header.seq, newest))
        self._add(self.frames, (decode_jpeg(s.payload.to_bytes(), header), header))

    def event(self, code: str, text: str = "", cause: str | None = None) -> bool:
        with self.lock:
            return any(e.code == code and text in e.text and cause in (None, e.cause) for e in self.events)

    def answer(self, cmd: Any, code: str) -> Event | None:
        """The simulator's ``code`` event answering the pilot's ``cmd`` (by session and seq)."""
        with self.lock:
            return next((e for e in self.events if e.code == code and e.answers(cmd, "pilot")), None)

    def last_state(self) -> State:
        with self.lock:
            return self.states[-1]

    def event_after(self, t_ns: int, code: str, cause: str | None = None) -> Event | None:
        with self.lock:
            return next(
                (e for e in self.events if e.stamp_ns > t_ns and e.code == code and cause in (None, e.cause)),
                None,
            )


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
    # The arena's outline for plots and the console: once a second on sim/map.
    got_map = Newest(hub, keys.arena_map())
    raw_map = got_map.wait(5.0)
    assert raw_map is not None
    outline = decode(raw_map.payload.to_bytes(), ArenaOutline, payload_limit(keys.arena_map()))
    assert (
        outline.arena == "testbed-low" and outline.extent == [0.0, 30.0, 0.0, 30.0] and len(outline.boxes) > 4
    )
    assert all(x0 < x1 and y0 < y1 for x0, y0, x1, y1 in outline.boxes)
    got_map.close()
    depth = np.frombuffer(payload, "<f2").reshape(meta["height"], meta["width"])
    assert 0.05 < float(depth.min()) < float(depth.max()) < 100
    # Each render's depth goes out before its frame: a subscriber pairing a frame with the newest
    # depth, in arrival order, holds that frame's own depth, not the previous one's (every pair).
    assert wait_until(lambda: sum(d is not None for _, d in list(seen.pairs)) >= 10, 30)
    paired = [(f, d) for f, d in list(seen.pairs) if d is not None]
    assert all(f == d for f, d in paired), [(f, d) for f, d in paired if f != d]
    st = seen.last_state()
    assert st.flying is False and st.pose_m is not None and st.collided is False and st.battery_pct > 90

    pub = reliable_publisher(hub, keys.cmd("pilot"))
    op = reliable_publisher(hub, keys.cmd("operator"))
    assert wait_matching(pub, 10) and wait_matching(op, 10)
    seq = Sequencer()

    def send(cmd: Any, publisher: Any = pub) -> Any:
        cmd.session = "test-pilot" if publisher is pub else "test-operator"
        publisher.put(encode(seq.stamp(cmd)))
        return cmd

    # Refusal on the ground, then take-off: typed answers naming each command, and the state.
    early = send(MoveCmd(op="forward", cm=50))
    assert wait_until(lambda: seen.answer(early, "refused") is not None, 10), Procs.output(p)
    refusal = seen.answer(early, "refused")
    assert refusal is not None and refusal.cause == "not_flying" and refusal.origin == "sim"
    up = send(TakeoffCmd())
    assert wait_until(lambda: seen.answer(up, "completed") is not None and seen.last_state().flying, 15), (
        Procs.output(p)
    )
    assert seen.answer(up, "accepted") is not None and seen.event("took_off")
    before = seen.last_state().pose_m
    assert before is not None
    fwd = send(MoveCmd(op="forward", cm=50))
    assert wait_until(lambda: seen.answer(fwd, "completed") is not None, 15), Procs.output(p)

    def moved() -> float:
        now = seen.last_state().pose_m
        assert now is not None and before is not None
        return float(np.hypot(now[0] - before[0], now[1] - before[1]))

    assert wait_until(lambda: abs(moved() - 0.5) < 0.02, 5), moved()

    # Garbage of every kind: an event each, and the simulator keeps going.
    pub.put(b"\xff not json")
    pub.put(b'{"kind": "move", "op": "forward", "cm": 900}')
    pub.put(b'{"kind": "teleport"}')
    old = seq.stamp(MoveCmd(op="cw", deg=10, session="test-pilot"))
    old.seq = 1  # replayed: not newer than what was applied in this session
    pub.put(encode(old))
    forged = send(StopCmd(source="operator"))  # a source field that is not its key's
    assert wait_until(lambda: seen.event("refused", cause="malformed"), 10)
    assert wait_until(lambda: seen.event("refused", "500", "out_of_range"), 10)  # cm 20..500
    assert wait_until(lambda: seen.event("refused", cause="replayed"), 10)
    assert wait_until(lambda: seen.answer(forged, "refused") is not None, 10)
    assert seen.answer(forged, "refused").cause == "wrong_source"  # type: ignore[union-attr]
    assert wait_until(lambda: sum(e.code == "refused" for e in list(seen.events)) >= 6, 10)

    # An operator command latches the pilot out until the operator releases it.
    send(MoveCmd(op="cw", deg=30), op)
    assert wait_until(lambda: seen.event("operator_latched"), 10)
    locked = send(LandCmd())
    assert wait_until(lambda: seen.answer(locked, "refused") is not None, 10)
    assert seen.answer(locked, "refused").cause == "latched"  # type: ignore[union-attr]
    send(ReleaseCmd(), op)
    assert wait_until(lambda: seen.event("operator_released"), 10)
    n_states = len(seen.states)
    assert wait_until(lambda: len(seen.states) > n_states + 3, 5)
    assert p.poll() is None, Procs.output(p)

    # Clean exit on SIGTERM, liveliness gone.
    p.send_signal(signal.SIGTERM)
    assert Procs.wait_exit(p, 15) == 0, Procs.output(p)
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
    assert Procs.wait_exit(p, 15) == 0, Procs.output(p)
    for sub in seen.subs:
        sub.undeclare()


#: A pilot in its own process (killed with SIGKILL by the test): a real Zenoh session with the
#: pilot's liveliness token and 10 Hz heartbeats; takes off, then renews a slow forward rc (the
#: wire's longest ttl, 1 s) every 0.3 s. After the kill the rc dead-man hovers it too (cause
#: ``rc_ttl``); the test waits for the pilot-loss rule's own hover and land (cause ``pilot_lost``).
PILOT_CHILD = """
import sys, time
from shared.keys import Keyspace, payload_limit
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


def test_sim_pilot_loss_hovers_at_1s_and_lands_at_5s(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace(vehicle="pilotloss")
    seen = Seen(hub, keys)
    alive = Presence(hub, keys.alive_any())
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "64x48", "--rate", "2",
        "--vehicle", "pilotloss", *zenoh_flags(zenoh_endpoint, listen=False), name="sim",
    )  # fmt: skip
    assert alive.wait_for(lambda a: keys.alive("sim") in a, 30), Procs.output(sim)
    pilot = procs.start("-c", PILOT_CHILD, zenoh_endpoint, "pilotloss", name="pilot")

    def speed() -> float:
        return max(abs(v) for v in seen.last_state().vel_cm_s) if seen.states else 0.0

    assert wait_until(lambda: seen.event("took_off") and speed() > 8, 40), Procs.output(pilot) + Procs.output(
        sim
    )
    assert alive.wait_for(lambda a: keys.alive("pilot") in a, 10)
    # A live pilot: no failsafe.
    assert not seen.event("hover") and not seen.event("land"), [e.text for e in seen.events]

    cut, t_cut = now_ns(), time.monotonic()
    pilot.send_signal(signal.SIGKILL)
    pilot.wait(10)

    # Hover at 1 s (liveliness gone at once, the last heartbeat <= 0.1 s before the kill).
    assert wait_until(lambda: seen.event_after(cut, "hover", "pilot_lost") is not None, 3.0), (
        [e.text for e in seen.events], Procs.output(sim)[-2000:],
    )  # fmt: skip
    hover = seen.event_after(cut, "hover", "pilot_lost")
    assert hover is not None and "no pilot" in hover.text
    hover_s = (hover.stamp_ns - cut) / 1e9
    assert 0.8 <= hover_s < 2.0, hover_s
    assert wait_until(lambda: speed() < 2 and seen.last_state().flying, 2.0), seen.last_state()

    # Land at 5 s (from the same moment), then on the ground after the descent (0.5 m/s).
    assert wait_until(
        lambda: seen.event_after(cut, "land", "pilot_lost") is not None, 7.0 - (time.monotonic() - t_cut)
    )
    land = seen.event_after(cut, "land", "pilot_lost")
    assert land is not None
    land_s = (land.stamp_ns - cut) / 1e9
    assert 4.8 <= land_s < 6.0, land_s
    assert wait_until(lambda: not seen.last_state().flying, 6.0), seen.last_state()
    # The event comes on its own key: Zenoh keeps no order between it and the state (CI once saw
    # the grounded state first). It must still come, promptly.
    assert wait_until(lambda: seen.event_after(cut, "landed") is not None, 2.0), [e.text for e in seen.events]
    # Telemetry keeps naming the rule that landed it (typed), for a pilot that missed the event.
    assert seen.last_state().landing_cause == "pilot_lost", seen.last_state()
    assert sim.poll() is None, Procs.output(sim)
    for sub in seen.subs:
        sub.undeclare()
    alive.close()


def test_sim_without_a_pilot_is_not_landed_and_flags_configure_the_rule(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    """A plain script (no heartbeat, no pilot token) flies on; with --pilot-hover-s 0 and a short
    --pilot-land-s, a pilot that stops beating (its token still up: hung) is landed, not hovered."""
    keys = Keyspace(vehicle="plain")
    seen = Seen(hub, keys)
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "64x48", "--rate", "2",
        "--pilot-hover-s", "0", "--pilot-land-s", "1.5",
        "--vehicle", "plain", *zenoh_flags(zenoh_endpoint, listen=False), name="sim",
    )  # fmt: skip
    assert wait_until(lambda: len(seen.states) >= 2, 30), Procs.output(sim)
    pub = reliable_publisher(hub, keys.cmd("pilot"))
    assert wait_matching(pub, 10)
    seq = Sequencer()
    pub.put(encode(seq.stamp(TakeoffCmd())))
    assert wait_until(lambda: seen.event("took_off"), 15), Procs.output(sim)
    t_up = time.monotonic()
    # Longer than the land time with no pilot ever seen: still flying, no failsafe.
    assert not wait_until(lambda: seen.event("land") or not seen.last_state().flying, 3.0)
    assert time.monotonic() - t_up >= 3.0

    # Now a pilot appears (its token), beats twice and hangs: landed 1.5 s later, no hover step.
    token = declare_alive(hub, keys, "pilot")
    hb = reliable_publisher(hub, keys.heartbeat())
    # The two beats must reach the simulator (routes form asynchronously): wait for its subscriber.
    assert wait_matching(hb, 10)
    hb_seq = Sequencer()
    for _ in range(2):
        hb.put(encode(hb_seq.stamp(Heartbeat())))
    cut = now_ns()
    assert wait_until(lambda: seen.event_after(cut, "land", "pilot_lost") is not None, 5.0), [
        e.text for e in seen.events
    ]
    assert "no pilot heartbeat" in seen.event_after(cut, "land", "pilot_lost").text  # type: ignore[union-attr]
    assert seen.event_after(cut, "hover", "pilot_lost") is None
    assert wait_until(lambda: not seen.last_state().flying, 6.0)
    token.undeclare()
    hb.undeclare()
    pub.undeclare()
    for sub in seen.subs:
        sub.undeclare()


#: An operator console in its own process (killed with SIGKILL by the test): the operator's
#: liveliness token, an operator take-off (the latch), then a slow forward rc renewed every 0.3 s.
OPERATOR_CHILD = """
import sys, time
from shared.keys import Keyspace, payload_limit
from shared.messages import RcCmd, Sequencer, TakeoffCmd, encode, new_session_id
from shared.transport import ZenohOptions, declare_alive, open_session, wait_matching
from tests.conftest import reliable_publisher
endpoint, vehicle = sys.argv[1:3]
s = open_session(ZenohOptions(connect=[endpoint], multicast=False))
keys = Keyspace(vehicle=vehicle)
token = declare_alive(s, keys, "operator")
cmd = reliable_publisher(s, keys.cmd("operator"))
assert wait_matching(cmd, 30)
seq, session = Sequencer(), new_session_id()
cmd.put(encode(seq.stamp(TakeoffCmd(session=session))))
print("operator up", flush=True)
while True:
    time.sleep(0.3)
    cmd.put(encode(seq.stamp(RcCmd(fb=15, ttl_ms=1000, session=session))))
"""


def test_sim_operator_loss_while_latched_hovers_then_lands(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    """The operator holds the latch (the pilot-loss rule is suspended) and its console dies: the
    simulator hovers at 1 s and lands at --operator-land-s, by the operator-loss rule."""
    keys = Keyspace(vehicle="oploss")
    seen = Seen(hub, keys)
    alive = Presence(hub, keys.alive_any())
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "64x48", "--rate", "2",
        "--operator-land-s", "3", "--vehicle", "oploss", *zenoh_flags(zenoh_endpoint, listen=False),
        name="sim",
    )  # fmt: skip
    try:
        assert alive.wait_for(lambda a: keys.alive("sim") in a, 30), Procs.output(sim)
        console = procs.start("-c", OPERATOR_CHILD, zenoh_endpoint, "oploss", name="console")
        assert wait_until(lambda: seen.event("took_off") and seen.event("operator_latched"), 40), (
            Procs.output(console) + Procs.output(sim)
        )
        assert alive.wait_for(lambda a: keys.alive("operator") in a, 10)
        cut = now_ns()
        console.send_signal(signal.SIGKILL)
        console.wait(10)
        assert wait_until(lambda: seen.event_after(cut, "hover", "operator_lost") is not None, 4.0), [
            (e.code, e.cause, e.text) for e in seen.events
        ]
        hover = seen.event_after(cut, "hover", "operator_lost")
        assert hover is not None and 0.8 <= (hover.stamp_ns - cut) / 1e9 < 2.0
        assert wait_until(lambda: seen.event_after(cut, "land", "operator_lost") is not None, 6.0)
        land = seen.event_after(cut, "land", "operator_lost")
        assert land is not None
        land_s = (land.stamp_ns - cut) / 1e9
        assert 2.8 <= land_s < 4.5, land_s
        assert wait_until(lambda: not seen.last_state().flying, 8.0)
        assert seen.event_after(cut, "land", "pilot_lost") is None  # the latch suspended that rule
        assert sim.poll() is None, Procs.output(sim)
    finally:
        for sub in seen.subs:
            sub.undeclare()
        alive.close()
