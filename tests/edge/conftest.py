"""A real edge relay in-process, on real UDP sockets to a real Tello emulator, and a real Zenoh
test pilot: the layers below the process-level integration tests, fast enough to test every rule."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import zenoh

from edge.failsafe import FailsafeConfig
from edge.relay import Edge, EdgeConfig
from edge.tello import TelloConfig
from shared.keys import SOURCES, Keyspace
from shared.messages import Command, Event, Heartbeat, Sequencer, State, decode, encode
from shared.transport import declare_alive, wait_matching, wait_until
from sim.tello import EmulatorConfig, OpenSpace, TelloEmulator, pattern_renderer
from sim.vehicle import Vehicle
from tests.conftest import free_port, reliable_publisher


class TestPilot:
    """A pilot made of a real Zenoh session: commands, heartbeat, liveliness; collects events/state."""

    __test__ = False

    def __init__(self, session: zenoh.Session, keys: Keyspace, role: str = "pilot") -> None:
        self.session = session
        self.keys = keys
        self.seq = Sequencer()
        # Reliable: the tests judge what the edge does with every command and heartbeat sent. With
        # the default (DROP), Zenoh's own send queue discards samples under a flood on a loaded
        # machine (seen: 370 of 400 gone before reaching the edge, the one valid rc among them).
        self._pubs = {src: reliable_publisher(session, keys.cmd(src)) for src in SOURCES}
        #: One session per source, as a pilot and an operator each have their own.
        self.sessions = {src: f"test-{src}" for src in SOURCES}
        self._hb = reliable_publisher(session, keys.heartbeat())
        self.events: list[Event] = []
        self.states: list[State] = []
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(keys.event_any(), self._on_event),
            session.declare_subscriber(keys.state(), self._on_state),
        ]
        self._token: Any = None
        self._beat = threading.Event()
        self._beater: threading.Thread | None = None

    def _on_event(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.events.append(decode(s.payload.to_bytes(), Event))

    def _on_state(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.states.append(decode(s.payload.to_bytes(), State))
            del self.states[:-50]

    def send(self, cmd: Command, source: str = "pilot") -> Command:
        """Publish ``cmd`` on ``cmd/<source>`` in that source's session; returns it (stamped)."""
        cmd.session = self.sessions[source]
        self._pubs[source].put(encode(self.seq.stamp(cmd)))
        return cmd

    def put_raw(self, payload: bytes, source: str = "pilot") -> None:
        self._put_matched(self._pubs[source], payload)

    def put_raw_heartbeat(self, payload: bytes) -> None:
        self._put_matched(self._hb, payload)

    @staticmethod
    def _put_matched(pub: zenoh.Publisher, payload: bytes) -> None:
        # Puts made before the edge's subscriber reaches this session are lost while routes form
        # (seen on a loaded machine: junk heartbeats sent at once after the rig's start never
        # arrived); a raw put is a test's one shot, so it waits for its subscriber first.
        assert wait_matching(pub, 5.0), "no subscriber matched the publisher within 5 s"
        pub.put(payload)

    def alive(self, on: bool = True) -> None:
        if on and self._token is None:
            self._token = declare_alive(self.session, self.keys, "pilot")
        elif not on and self._token is not None:
            self._token.undeclare()
            self._token = None

    def heartbeat(self, on: bool = True, hz: float = 10.0) -> None:
        if on and self._beater is None:
            self._beat.clear()
            hb_seq = Sequencer()

            def loop() -> None:
                while not self._beat.wait(1.0 / hz):
                    self._hb.put(encode(hb_seq.stamp(Heartbeat())))

            self._beater = threading.Thread(target=loop, daemon=True)
            self._beater.start()
        elif not on and self._beater is not None:
            self._beat.set()
            self._beater.join(1.0)
            self._beater = None

    def event_since(self, t0: int, code: str, text: str = "", cause: str | None = None) -> Event | None:
        with self._lock:
            for e in self.events:
                if e.stamp_ns >= t0 and e.code == code and text in e.text and cause in (None, e.cause):
                    return e
        return None

    def answer(self, cmd: Command, code: str, source: str = "pilot") -> Event | None:
        """The vehicle's ``code`` event answering ``cmd`` (matched by session and seq)."""
        with self._lock:
            return next((e for e in self.events if e.code == code and e.answers(cmd, source)), None)

    def wait_answer(self, cmd: Command, code: str, timeout_s: float = 5.0, source: str = "pilot") -> Event:
        if not wait_until(lambda: self.answer(cmd, code, source) is not None, timeout_s):
            with self._lock:
                seen = [(e.code, e.cause, e.cmd_seq, e.text) for e in self.events]
            raise AssertionError(f"no {code!r} answering {cmd.KIND} seq {cmd.seq}; events: {seen}")
        e = self.answer(cmd, code, source)
        assert e is not None
        return e

    def wait_event(
        self, code: str, text: str = "", timeout_s: float = 5.0, since_ns: int = 0, cause: str | None = None
    ) -> Event:
        found: list[Event] = []

        def pred() -> bool:
            e = self.event_since(since_ns, code, text, cause)
            if e is not None:
                found.append(e)
            return e is not None

        if not wait_until(pred, timeout_s):
            with self._lock:
                seen = [(e.code, e.cause, e.text) for e in self.events]
            raise AssertionError(f"no {code!r} event containing {text!r} in {timeout_s} s; events: {seen}")
        return found[0]

    def newest_state(self) -> State | None:
        with self._lock:
            return self.states[-1] if self.states else None

    def close(self) -> None:
        self.heartbeat(False)
        self.alive(False)
        for s in self._subs:
            s.undeclare()


@dataclass
class Rig:
    edge: Edge
    emu: TelloEmulator
    vehicle: Vehicle
    pilot: TestPilot
    ports: dict[str, int]
    keys: Keyspace
    stop: threading.Event = field(default_factory=threading.Event)

    def restart_emulator(self) -> None:
        self.emu = TelloEmulator(self.vehicle, self.emu.render, self.emu.config).start()

    def fly(self) -> None:
        """Take off through the relay (pilot present) and wait until flying."""
        from shared.messages import TakeoffCmd

        assert wait_until(lambda: self.edge._sdk_ready.is_set(), 5.0), "edge never reached SDK mode"
        assert wait_until(lambda: not self.edge.preflight(), 5.0), self.edge.preflight()
        self.pilot.send(TakeoffCmd())
        assert wait_until(lambda: self.edge.flying, 10.0), "no takeoff"


def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def make_rig(
    pair: tuple[zenoh.Session, zenoh.Session],
    failsafe: FailsafeConfig,
    vehicle: Vehicle | None = None,
    emu_fps: float = 15.0,
    edge: dict[str, Any] | None = None,
    cmd_link: Callable[[int], int] | None = None,
) -> Rig:
    """``cmd_link``, given the emulator's command port, returns the port the edge sends to (a proxy's)."""
    edge_s, pilot_s = pair
    keys = Keyspace(vehicle=f"t{time.monotonic_ns() % 100000}")
    ports = {"cmd": udp_port(), "state": udp_port(), "video": udp_port()}
    veh = vehicle or Vehicle(OpenSpace())
    emu_cfg = EmulatorConfig(
        cmd_port=ports["cmd"],
        state_port=ports["state"],
        video_port=ports["video"],
        bind_ip="127.0.0.1",
        render_size=(160, 120),
        fps=emu_fps,
        render_fps=15.0,
    )
    emu = TelloEmulator(veh, pattern_renderer(veh, (160, 120)), emu_cfg).start()
    cmd_port = cmd_link(ports["cmd"]) if cmd_link is not None else ports["cmd"]
    tello = TelloConfig(
        ip="127.0.0.1", cmd_port=cmd_port, state_port=ports["state"], video_port=ports["video"]
    )
    cfg = EdgeConfig(tello=tello, failsafe=failsafe, bind_ip="127.0.0.1", **(edge or {}))
    relay = Edge(edge_s, keys, cfg).start()
    pilot = TestPilot(pilot_s, keys)
    rig = Rig(relay, emu, veh, pilot, ports, keys)
    threading.Thread(target=relay.run, args=(rig.stop,), daemon=True).start()
    return rig


@pytest.fixture
def rig_factory(zenoh_pair: tuple[zenoh.Session, zenoh.Session]) -> Iterator[Any]:
    made: list[Rig] = []

    def factory(
        vehicle: Vehicle | None = None,
        emu_fps: float = 15.0,
        edge: dict[str, Any] | None = None,
        cmd_link: Callable[[int], int] | None = None,
        **failsafe: Any,
    ) -> Rig:
        r = make_rig(zenoh_pair, FailsafeConfig(**failsafe), vehicle, emu_fps, edge, cmd_link)
        made.append(r)
        return r

    yield factory
    for r in made:
        r.stop.set()
        r.pilot.close()
        r.edge.close()
        r.emu.stop()
