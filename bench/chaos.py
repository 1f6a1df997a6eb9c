"""Chaos bench: faults against the real programs on loopback, measured where they matter.

Each scenario runs ``python -m sim --tello`` (the Tello emulator), ``python -m edge`` and the real
``python -m gcs fly --takeoff --depth sim-truth``; a UDP proxy in this process sits between the
edge and the emulator's command port and stamps every SDK command the "drone" receives, on this
process's monotonic clock, the same clock that stamps the fault:

- ``pilot``: the pilot killed with ``kill -9`` or frozen with ``kill -STOP``, with or without a
  frozen subscriber (a ``gcs record`` stopped with SIGSTOP 2 s before the fault), peer to peer
  (everyone connects to the edge's listener) or through a router: time from the fault to the first
  ``rc 0 0 0 0`` and to ``land`` at the emulator, and the camera and state rates a healthy
  subscriber (this process) sees in the 5 s after the fault against the 5 s before;
- ``poison``: a flying pilot and a healthy ``gcs record``; three floods of every poison of the
  issue (JSON nested 1000 deep, as a payload and as an attachment; ints past 64 bits; 5 MB of
  random bytes; a JPEG that claims 16000x16000; random bytes) on every key the programs subscribe
  to: process exits, tracebacks in their logs, RSS after each flood and peak (VmHWM);
- ``flood``: a bench pilot's ``stop`` at 5 Hz, 10 s without then 10 s with a foreign peer's
  garbage on cmd/pilot and cmd/operator at 2000/s: valid commands left unanswered, answer latency
  (the edge's ``accepted``/``completed``/``refused`` for that session and seq) p50 and p99;
- ``router``: the router (a Zenoh session in router mode, its own process) killed and restarted
  3 s later on the same port: time from its restart to the edge's ``pilot_back`` (both clients
  reconnected and a heartbeat through), whether the vehicle was still flying, and whether the
  pilot resumed (its ``pilot_resume`` event and a new move acknowledged) without a restart.

    .venv/bin/python bench/chaos.py [--trials 10] [--scenarios pilot,router] [--out docs/results/chaos]

Prints a table and writes ``chaos.json`` and ``chaos.md`` under ``--out``; the load average is
printed beside the figures (the machine is shared). ``tests/chaos`` runs the same code with one
trial each and asserts the issue's bounds with margin.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402

from shared.keys import Keyspace  # noqa: E402
from shared.messages import CameraHeader, DropCounter, Event, State, decode  # noqa: E402
from shared.tello_link import TelloPorts  # noqa: E402
from shared.transport import ZenohOptions, free_port, open_session, safe_callback, wait_until  # noqa: E402

KEYS = Keyspace()


def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


# ---------------------------------------------------------------- processes


log = logging.getLogger("chaos")


class Procs:
    """Child processes with their output in log files; always cleaned up (SIGCONT first)."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str, stdout: int | None = None) -> subprocess.Popen[bytes]:
        log = open(self.logdir / f"{name}-{len(self.procs)}.log", "wb")  # noqa: SIM115 - closed with the process
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        p = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            stdout=stdout if stdout is not None else log,
            stderr=log if stdout is not None else subprocess.STDOUT,
            env=env,
        )
        p.log_path = log.name  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    @staticmethod
    def output(p: subprocess.Popen[bytes]) -> str:
        return Path(p.log_path).read_text(errors="replace")  # type: ignore[attr-defined]

    @staticmethod
    def end(p: subprocess.Popen[bytes]) -> None:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGCONT)
                p.terminate()
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            self.end(p)


class RouterProc:
    """A Zenoh router in its own process (as zenohd would be), to kill and restart on one port."""

    def __init__(self, procs: Procs) -> None:
        self.procs = procs
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc: subprocess.Popen[bytes] | None = None
        #: time.time() when the (re)started router first accepted a TCP connection.
        self.up_wall = 0.0

    def start(self) -> None:
        p = self.procs.start(
            "router", __file__, "--role", "router", "--listen", self.endpoint, stdout=subprocess.PIPE
        )
        # "Back" is when its port accepts a connection (probed from here), not when it says so:
        # under load its own line came up to 0.4 s after clients had already reconnected.
        host, port = self.endpoint.removeprefix("tcp/").rsplit(":", 1)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and p.poll() is None:
            try:
                socket.create_connection((host, int(port)), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.005)
        self.up_wall = time.time()
        assert p.stdout is not None
        if not p.stdout.readline().decode().strip():
            raise RuntimeError(f"the router did not start: {Procs.output(p)[-2000:]}")
        self.proc = p

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(5)

    def flags(self) -> list[str]:
        """Clients of the router, as in the secure profile: peers would find each other through it
        and connect directly, and its outage would cut nothing."""
        return ["--no-multicast", "--zenoh-mode", "client", "--connect", self.endpoint]


def router_main(listen: str) -> int:
    with open_session(ZenohOptions(mode="router", listen=[listen], multicast=False)):
        print(time.time(), flush=True)
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
    return 0


class UdpProxy:
    """Between the edge and the emulator's command port: forwards both ways and stamps each SDK
    command the emulator receives (monotonic clock of this process)."""

    def __init__(self, upstream_port: int) -> None:
        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.down.bind(("127.0.0.1", 0))
        self.port = int(self.down.getsockname()[1])
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.connect(("127.0.0.1", upstream_port))
        self.down.settimeout(0.2)
        self.up.settimeout(0.2)
        self._client: tuple[str, int] | None = None
        self._lock = threading.Lock()
        self.log: list[tuple[float, str]] = []
        self._stop = threading.Event()
        for target in (self._to_drone, self._to_edge):
            threading.Thread(target=target, daemon=True).start()

    def _to_drone(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.down.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            now = time.monotonic()
            self._client = addr
            with self._lock:
                self.log.append((now, data.decode(errors="replace").strip()))
            with contextlib.suppress(OSError):  # the emulator is down: the edge's link rules see it
                self.up.send(data)

    def _to_edge(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.up.recv(4096)
            except (TimeoutError, OSError):
                continue
            if self._client is not None:
                self.down.sendto(data, self._client)

    def first_after(self, t: float, pred: Callable[[str], bool]) -> float | None:
        with self._lock:
            return next((at for at, text in self.log if at >= t and pred(text)), None)

    def close(self) -> None:
        self._stop.set()
        self.down.close()
        self.up.close()


class Watch:
    """A healthy subscriber: camera and state arrival times, the newest state, every event, and
    each camera frame's seq (its header's), to tell frames the edge never sent from frames that
    did not reach this subscriber."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.camera: list[float] = []
        #: (arrival, seq) of every camera frame whose header decoded.
        self.camera_seq: list[tuple[float, int]] = []
        self.state: list[float] = []
        self.newest: State | None = None
        self.events: list[tuple[float, str, Event]] = []
        # safe_callback: the poison scenario's own puts reach this session's subscribers too.
        self.drops = DropCounter("chaos watch", log)
        self._subs = [
            session.declare_subscriber(KEYS.camera(), safe_callback(self._on_camera, self.drops)),
            session.declare_subscriber(KEYS.state(), safe_callback(self._on_state, self.drops)),
            session.declare_subscriber(KEYS.event_any(), safe_callback(self._on_event, self.drops)),
        ]

    def _arrive(self, times: list[float]) -> None:
        with self._lock:
            times.append(time.monotonic())

    def _on_camera(self, s: zenoh.Sample) -> None:
        self._arrive(self.camera)
        if s.attachment is not None:
            head = decode(s.attachment.to_bytes(), CameraHeader)
            with self._lock:
                self.camera_seq.append((time.monotonic(), head.seq))

    def delivered(self, t0: float, t1: float) -> float | None:
        """Of the frames the edge numbered between the first and the last one that arrived here in
        [t0, t1), the fraction that arrived (None: fewer than two arrived)."""
        with self._lock:
            seqs = [q for t, q in self.camera_seq if t0 <= t < t1]
        if len(seqs) < 2:
            return None
        return len(set(seqs)) / (max(seqs) - min(seqs) + 1)

    def _on_state(self, s: zenoh.Sample) -> None:
        st = decode(s.payload.to_bytes(), State)
        with self._lock:
            self.state.append(time.monotonic())
            self.newest = st

    def _on_event(self, s: zenoh.Sample) -> None:
        ev = decode(s.payload.to_bytes(), Event)
        origin = KEYS.event_origin(str(s.key_expr)) or ""
        with self._lock:
            self.events.append((time.monotonic(), origin, ev))

    def rate(self, times: list[float], t0: float, t1: float) -> float:
        with self._lock:
            return sum(1 for t in times if t0 <= t < t1) / (t1 - t0)

    def flying(self) -> bool:
        with self._lock:
            return self.newest is not None and self.newest.flying

    def progress(self) -> float:
        with self._lock:
            st = self.newest
        return 0.0 if st is None or st.extra is None else float(st.extra.get("est_moves_m", 0.0))

    def event(self, since: float, code: str, origin: str | None = None) -> tuple[float, Event] | None:
        with self._lock:
            for at, o, ev in self.events:
                if at >= since and ev.code == code and origin in (None, o):
                    return at, ev
        return None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


# ---------------------------------------------------------------- the rig


@dataclass
class Rig:
    procs: Procs
    topology: str
    proxy: UdpProxy
    watch: Watch
    session: zenoh.Session
    flags: list[str]
    router: RouterProc | None = None
    out: Path = field(default_factory=lambda: Path(tempfile.mkdtemp(prefix="chaos-")))

    def start_pilot(self, name: str = "pilot") -> subprocess.Popen[bytes]:
        return self.procs.start(
            name, "-m", "gcs", "fly", "--takeoff", "--depth", "sim-truth", "--vehicle-wait", "60",
            "--out", str(self.out / name), *self.flags,
        )  # fmt: skip

    def fly_until_moving(self, timeout_s: float = 90.0) -> subprocess.Popen[bytes]:
        """A fresh pilot that took off and acknowledged at least one move."""
        assert wait_until(lambda: not self.watch.flying(), 30.0), "the vehicle is still flying"
        t0 = time.monotonic()
        pilot = self.start_pilot()
        ok = wait_until(
            lambda: self.watch.event(t0, "took_off") is not None or pilot.poll() is not None, timeout_s
        )
        if not ok or pilot.poll() is not None:
            raise RuntimeError(f"no take-off: {Procs.output(pilot)[-3000:]}")
        start = self.watch.progress()
        if not wait_until(lambda: self.watch.progress() >= start + 0.2, 40.0):
            raise RuntimeError(f"the pilot does not move the vehicle: {Procs.output(pilot)[-3000:]}")
        return pilot

    def close(self) -> None:
        self.watch.close()
        self.proxy.close()
        self.procs.stop_all()
        self.session.close()


def start_rig(procs: Procs, topology: str) -> Rig:
    """Emulator + edge (+ router), a healthy watcher here; ``topology``: ``p2p`` (everyone connects
    to the edge's listener) or ``router``."""
    ports = TelloPorts.free()
    proxy = UdpProxy(ports.cmd)
    router: RouterProc | None = None
    if topology == "router":
        router = RouterProc(procs)
        router.start()
        flags = router.flags()
        edge_flags = flags
    else:
        ep = f"tcp/127.0.0.1:{free_port()}"
        flags = ["--no-multicast", "--connect", ep]
        edge_flags = ["--no-multicast", "--listen", ep]
    emu_tello = ports.flags()
    edge_tello = ports.flags(cmd=proxy.port)
    edge = procs.start(
        "edge", "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", *edge_tello, *edge_flags
    )
    procs.start(
        "emulator", "-m", "sim", "--tello", "--tello-bind", "127.0.0.1", "--publish-depth", *emu_tello, *flags
    )
    mode = "client" if router is not None else "peer"
    session = open_session(ZenohOptions(mode=mode, connect=[flags[-1]], multicast=False))
    watch = Watch(session)
    rig = Rig(procs, topology, proxy, watch, session, flags, router)
    if not wait_until(lambda: watch.newest is not None and len(watch.camera) > 5, 60.0):
        rig.close()
        raise RuntimeError(f"no state or video from the edge: {Procs.output(edge)[-3000:]}")
    return rig


# ---------------------------------------------------------------- scenarios


def pilot_fault(rig: Rig, fault: str, frozen_recorder: bool) -> dict[str, Any]:
    """One trial: fly, (freeze a recorder), kill -9 / kill -STOP the pilot, measure at the drone."""
    recorder = None
    if frozen_recorder:
        recorder = rig.procs.start(
            "recorder", "-m", "gcs", "record", "--out", str(rig.out / f"rec-{time.monotonic_ns()}.mcap"),
            "--no-progress", *rig.flags,
        )  # fmt: skip
    pilot = rig.fly_until_moving()
    try:
        # The healthy subscriber's rates before anything froze: the reference.
        t_ref = time.monotonic()
        if recorder is not None:
            if recorder.poll() is not None:
                raise RuntimeError(f"the recorder exited: {Procs.output(recorder)[-2000:]}")
            recorder.send_signal(signal.SIGSTOP)
            time.sleep(2.0)  # its socket buffers fill: a laptop asleep mid-recording
        t0 = time.monotonic()
        pilot.send_signal(signal.SIGKILL if fault == "kill9" else signal.SIGSTOP)
        wait_until(lambda: rig.proxy.first_after(t0, lambda t: t == "land") is not None, 12.0)
        hover = rig.proxy.first_after(t0, lambda t: t == "rc 0 0 0 0")
        land = rig.proxy.first_after(t0, lambda t: t == "land")
        w = rig.watch
        out = {
            "fault": fault,
            "frozen_recorder": frozen_recorder,
            "topology": rig.topology,
            "hover_s": None if hover is None else round(hover - t0, 3),
            "land_s": None if land is None else round(land - t0, 3),
            "camera_hz_before": round(w.rate(w.camera, t_ref - 5.0, t_ref), 2),
            "camera_hz_after": round(w.rate(w.camera, t0, t0 + 5.0), 2),
            # Rate is the source's too (on 2 cores the emulator and the edge's codec slow down
            # with the load); delivery is the subscriber's share of what the edge sent.
            "camera_delivered_after": w.delivered(t0, t0 + 5.0),
            "state_hz_before": round(w.rate(w.state, t_ref - 5.0, t_ref), 2),
            "state_hz_after": round(w.rate(w.state, t0, t0 + 5.0), 2),
        }
        wait_until(lambda: time.monotonic() > t0 + 5.0 and not w.flying(), 10.0)
        return out
    finally:
        pilot.kill()
        pilot.wait(5)
        if recorder is not None:
            Procs.end(recorder)


def router_outage(rig: Rig, pilot: subprocess.Popen[bytes], down_s: float = 3.0) -> dict[str, Any]:
    """One trial with a flying ``pilot``: kill the router, restart it ``down_s`` later, see who
    comes back (the edge's ``pilot_back``; the pilot's ``pilot_resume`` and a new move)."""
    assert rig.router is not None
    t0 = time.monotonic()
    rig.router.kill()
    time.sleep(down_s)
    rig.router.start()
    w = rig.watch
    wait_until(lambda: w.event(t0, "pilot_back", "edge") is not None, 10.0)
    got = w.event(t0, "pilot_back", "edge")
    reconnect = None if got is None else round(got[1].stamp_ns / 1e9 - rig.router.up_wall, 3)
    progress = w.progress()
    resumed = wait_until(lambda: w.event(t0, "pilot_resume", "pilot") is not None, 10.0)
    moved = wait_until(lambda: w.progress() >= progress + 0.2, 30.0)
    return {
        "down_s": down_s,
        "reconnect_s": reconnect,
        "edge_landed": w.event(t0, "land", "edge") is not None,
        "still_flying": w.flying(),
        "pilot_resumed": resumed,
        "moved_after": moved,
        "pilot_alive": pilot.poll() is None,
    }


def end_pilot(pilot: subprocess.Popen[bytes]) -> int:
    """SIGTERM (the pilot lands and writes its summary), SIGKILL if it does not end in 30 s."""
    pilot.terminate()
    try:
        return pilot.wait(30)
    except subprocess.TimeoutExpired:
        pilot.kill()
        return pilot.wait(5)


#: Every one invalid (a valid operator command, even ``{"kind": "rc"}`` with its default ttl, would
#: rightly latch the pilot out: a forger's job, not a flood's; the secure profile stops that one).
GARBAGE = [
    b"",
    b"\x00\xff" * 40,
    b"{",
    b"null",
    b'{"kind": "rc", "ttl_ms": 60000}',
    json.dumps({"kind": "rc", "lr": 0, "fb": 900, "ud": 0, "yaw": 0, "ttl_ms": 300}).encode(),
    json.dumps({"kind": "go", "x": 0, "y": 0, "z": 0, "speed": 50}).encode(),
    json.dumps({"v": 7, "kind": "takeoff"}).encode(),
    b"[" * 5000,
]


def flood_main(connect: str, rate_hz: float, seconds: float) -> int:
    """A foreign peer: garbage on cmd/pilot and cmd/operator at ``rate_hz`` for ``seconds``."""
    with open_session(ZenohOptions(connect=[connect], multicast=False)) as s:
        pubs = [s.declare_publisher(KEYS.cmd(src)) for src in ("pilot", "operator")]
        time.sleep(1.0)  # routes form
        print("flooding", flush=True)
        t0 = time.monotonic()
        n = 0
        while (now := time.monotonic()) - t0 < seconds:
            pubs[n % 2].put(GARBAGE[n % len(GARBAGE)])
            n += 1
            ahead = t0 + n / rate_hz - now
            if ahead > 0:
                time.sleep(ahead)
        print(n, flush=True)
    return 0


class BenchPilot:
    """A pilot made of this process's session: liveliness, a 10 Hz heartbeat, commands; it waits
    for each command's answer (matched by session and seq)."""

    def __init__(self, rig: Rig) -> None:
        from shared.messages import Heartbeat, Sequencer, encode, new_session_id
        from shared.transport import declare_alive

        self.rig = rig
        self.seq = Sequencer()
        self.session_id = new_session_id()
        self._encode = encode
        self._pub = rig.session.declare_publisher(KEYS.cmd("pilot"))
        hb = rig.session.declare_publisher(KEYS.heartbeat())
        self._token = declare_alive(rig.session, KEYS, "pilot")
        self._stop = threading.Event()

        def beat() -> None:
            while not self._stop.wait(0.1):
                hb.put(encode(self.seq.stamp(Heartbeat())))

        threading.Thread(target=beat, daemon=True).start()

    def send(self, cmd: Any) -> tuple[float, Any]:
        cmd.session = self.session_id
        t = time.monotonic()
        self._pub.put(self._encode(self.seq.stamp(cmd)))
        return t, cmd

    def answer_s(self, t: float, cmd: Any, timeout_s: float) -> float | None:
        """Seconds from ``t`` to the vehicle's first answer to ``cmd``, None if none came."""

        def find() -> float | None:
            with self.rig.watch._lock:
                for at, origin, ev in self.rig.watch.events:
                    if at >= t and origin == "edge" and ev.answers(cmd, "pilot"):
                        return at - t
            return None

        wait_until(lambda: find() is not None, timeout_s)
        return find()

    def answers(self, t: float, cmd: Any) -> list[Event]:
        """The vehicle's answers to ``cmd`` since ``t`` (refusals name their cause)."""
        with self.rig.watch._lock:
            return [
                ev
                for at, o, ev in self.rig.watch.events
                if at >= t and o == "edge" and ev.answers(cmd, "pilot")
            ]

    def take_off(self, timeout_s: float = 60.0) -> None:
        """Take off, again while the edge refuses for a passing reason (its preflight: no video or
        state for a moment, as on a loaded machine); a RuntimeError naming what it said else."""
        from shared.messages import TakeoffCmd

        t_end = time.monotonic() + timeout_s
        said: list[str] = []
        while time.monotonic() < t_end:
            t, cmd = self.send(TakeoffCmd(ttl_ms=3000))
            self.answer_s(t, cmd, 20.0)
            got = self.answers(t, cmd)
            said += [f"{ev.code} ({ev.cause}): {ev.text}" for ev in got]
            if any(ev.code == "refused" and ev.cause == "preflight" for ev in got):
                log.warning("take-off refused by the preflight (%s): again in 1 s", said[-1])
                time.sleep(1.0)
                continue
            if got and wait_until(self.rig.watch.flying, 20.0):
                return
            break
        raise RuntimeError(f"the bench pilot's take-off failed; the edge said: {said or 'nothing'}")

    def close(self) -> None:
        self._stop.set()
        self._token.undeclare()


def command_flood(
    rig: Rig, rate_hz: float = 2000.0, seconds: float = 10.0, cmd_hz: float = 5.0
) -> dict[str, Any]:
    """``stop`` commands at ``cmd_hz`` from a bench pilot, without then with a foreign peer's
    garbage flood at ``rate_hz`` on cmd/pilot and cmd/operator: answers lost and answer latency."""
    from shared.messages import LandCmd, StopCmd

    pilot = BenchPilot(rig)
    try:
        pilot.take_off()
        time.sleep(3.0)  # the take-off ends (the Tello's ok)

        def phase() -> list[float | None]:
            sent = []
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                sent.append(pilot.send(StopCmd(ttl_ms=1000)))
                time.sleep(1.0 / cmd_hz)
            return [pilot.answer_s(t, c, 5.0) for t, c in sent]

        quiet = phase()
        flood = rig.procs.start(
            "flood", __file__, "--role", "flood", "--listen", rig.flags[-1], "--rate", str(rate_hz),
            "--seconds", str(seconds + 3.0), stdout=subprocess.PIPE,
        )  # fmt: skip
        assert flood.stdout is not None
        flood.stdout.readline()
        time.sleep(0.5)
        flooded = phase()
        flood.wait(30)
        garbage = int(flood.stdout.readline() or 0)
        t, cmd = pilot.send(LandCmd())
        pilot.answer_s(t, cmd, 10.0)
        wait_until(lambda: not rig.watch.flying(), 15.0)
    finally:
        pilot.close()

    def stats(xs: list[float | None]) -> dict[str, Any]:
        got = sorted(x * 1000 for x in xs if x is not None)
        if not got:
            return {"sent": len(xs), "lost": len(xs)}
        p99 = got[min(len(got) - 1, round(0.99 * (len(got) - 1)))]
        return {"sent": len(xs), "lost": len(xs) - len(got), "p50_ms": round(statistics.median(got), 1),
                "p99_ms": round(p99, 1)}  # fmt: skip

    return {"rate_hz": rate_hz, "garbage_sent": garbage, "quiet": stats(quiet), "flood": stats(flooded)}


def poison_payloads() -> list[tuple[str, bytes, bytes | None]]:
    """(name, payload, attachment): what the issue's attacks sent, one of each."""
    import numpy as np

    from shared.camera import encode_jpeg

    bomb = bytearray(encode_jpeg(np.zeros((16, 16, 3), np.uint8)))
    i = bomb.index(b"\xff\xc0")
    bomb[i + 5 : i + 9] = struct.pack(">HH", 16000, 16000)  # a JPEG that claims 16000x16000
    deep = b"[" * 1000 + b"]" * 1000
    huge_int = json.dumps({"v": 1, "kind": "land", "seq": 2**64, "stamp_ns": 10**30, "ttl_ms": 10**20})
    rng = np.random.default_rng(0)
    return [
        ("deep", deep, None),
        ("deep_attachment", bytes(bomb), deep),
        ("huge_ints", huge_int.encode(), None),
        ("5MB", rng.integers(0, 256, 5 * 1024 * 1024, dtype=np.uint8).tobytes(), None),
        ("jpeg_16000", bytes(bomb), json.dumps({"v": 1, "width": 16000, "height": 16000}).encode()),
        ("random", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(), None),
    ]


def poison_keys() -> list[str]:
    """Every key a program of the rig subscribes to (``shared.keys``)."""
    k = KEYS
    return [
        k.camera(), k.state(), k.cmd("pilot"), k.cmd("operator"), k.event("edge"), k.event("sim"),
        k.event("pilot"), k.event("operator"), k.heartbeat(), k.depth(), k.decision(), k.truth_depth(),
        k.arena_map(), k.truth_pose(),
    ]  # fmt: skip


def memory_mb(pid: int) -> dict[str, float]:
    """A process's memory in MB, from /proc (Linux): ``rss`` (VmRSS), ``peak`` (VmHWM), and the
    resident set split into ``anon`` (its own heap) and ``shmem`` (shared memory it mapped: on one
    host Zenoh carries samples over 3 KB in each sender's shared-memory pool, 16 MB by default,
    which every receiver maps and counts in its RSS as it reads them)."""
    fields = {"VmRSS:": "rss", "VmHWM:": "peak", "RssAnon:": "anon", "RssShmem:": "shmem"}
    got = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name = line.split(None, 1)[0] if line else ""
        if name in fields:
            got[fields[name]] = round(int(line.split()[1]) / 1024, 1)
    return got


def poison_floods(rig: Rig, floods: int = 3, repeat: int = 3) -> dict[str, Any]:
    """A flying pilot and a healthy recorder; ``floods`` rounds of every poison on every key;
    process exits, tracebacks and memory (RSS after each flood, peak) of the edge, emulator,
    pilot and recorder."""
    recorder = rig.procs.start(
        "recorder", "-m", "gcs", "record", "--out", str(rig.out / "poison.mcap"), "--no-progress", *rig.flags
    )
    pilot = rig.fly_until_moving()
    named = {"edge": rig.procs.procs[0], "emulator": rig.procs.procs[1], "pilot": pilot, "recorder": recorder}
    pubs = {
        key: rig.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for key in poison_keys()
    }
    payloads = poison_payloads()
    try:
        base = {n: memory_mb(p.pid) for n, p in named.items()}
        after: dict[str, list[dict[str, float]]] = {n: [] for n in named}
        sent = 0
        for _ in range(floods):
            for _r in range(repeat):
                for pub in pubs.values():
                    for _name, payload, att in payloads:
                        pub.put(payload, attachment=att)
                        sent += 1
            time.sleep(2.0)  # let every process digest it
            for n, p in named.items():
                if p.poll() is None:
                    after[n].append(memory_mb(p.pid))
        peak = {n: memory_mb(p.pid)["peak"] for n, p in named.items() if p.poll() is None}
        alive = {n: p.poll() is None for n, p in named.items()}
        flying = rig.watch.flying()
    finally:
        for pub in pubs.values():
            pub.undeclare()
        end_pilot(pilot)
        recorder.send_signal(signal.SIGINT)
        try:
            recorder.wait(20)
        except subprocess.TimeoutExpired:
            recorder.kill()
    tracebacks = {n: Procs.output(p).count("Traceback") for n, p in named.items()}
    return {
        "messages": sent,
        "floods": floods,
        "keys": len(pubs),
        "alive": alive,
        "still_flying": flying,
        "tracebacks": tracebacks,
        "rss_base_mb": {n: m["rss"] for n, m in base.items()},
        "rss_after_floods_mb": {n: [m["rss"] for m in ms] for n, ms in after.items()},
        "rss_peak_mb": peak,
        # The split of each figure above (memory_mb): growth in ``anon`` is the process's own.
        "anon_base_mb": {n: m["anon"] for n, m in base.items()},
        "anon_after_floods_mb": {n: [m["anon"] for m in ms] for n, ms in after.items()},
        "shmem_after_floods_mb": {n: [m["shmem"] for m in ms] for n, ms in after.items()},
        "recorder_exit": recorder.returncode,
    }


# ---------------------------------------------------------------- report


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def summarize(rows: list[dict[str, Any]], key: str) -> dict[str, Any]:
    vals = [r[key] for r in rows if r.get(key) is not None]
    if not vals:
        return {"n": 0}
    vals.sort()
    p = lambda q: vals[min(len(vals) - 1, round(q * (len(vals) - 1)))]  # noqa: E731
    return {
        "n": len(vals),
        "p50": round(statistics.median(vals), 3),
        "p90": p(0.9),
        "max": max(vals),
        "min": min(vals),
    }


def _pct(ratios: list[float]) -> str:
    """Ratios (a rate after the fault over the rate before, a share delivered) p50 / min, in %."""
    if not ratios:
        return "-"
    return f"{100 * statistics.median(ratios):.0f} / {100 * min(ratios):.0f}"


def table(results: dict[str, Any]) -> str:
    lines = []
    pilot = results.get("pilot", {})
    if pilot:
        lines += [
            "| pilot fault | topology | frozen recorder | trials | hover p50 / max (s) | land p50 / max (s) "
            "| camera kept p50 / min (%) | camera delivered p50 / min (%) | state kept p50 / min (%) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name, rows in pilot.items():
            h, la = summarize(rows, "hover_s"), summarize(rows, "land_s")
            cam = [r["camera_hz_after"] / r["camera_hz_before"] for r in rows if r["camera_hz_before"]]
            st = [r["state_hz_after"] / r["state_hz_before"] for r in rows if r["state_hz_before"]]
            dl = [r["camera_delivered_after"] for r in rows if r.get("camera_delivered_after") is not None]
            fault, topo, rec = name.split("/")
            miss = sum(1 for r in rows if r["hover_s"] is None or r["land_s"] is None)
            lines.append(
                f"| {fault} | {topo} | {rec} | {len(rows)}{f' ({miss} missing)' if miss else ''} "
                f"| {h.get('p50', '-')} / {h.get('max', '-')} | {la.get('p50', '-')} / {la.get('max', '-')} "
                f"| {_pct(cam)} | {_pct(dl)} | {_pct(st)} |"
            )
    router = results.get("router", [])
    if router:
        r = summarize(router, "reconnect_s")
        lines += [
            "",
            "| router down 3 s | trials | reconnect p50 / max (s) | edge landed | pilot resumed "
            "| moved after |",
            "|---|---|---|---|---|---|",
            f"| through a router | {len(router)} | {r.get('p50', '-')} / {r.get('max', '-')} "
            f"| {sum(x['edge_landed'] for x in router)} | {sum(x['pilot_resumed'] for x in router)} "
            f"| {sum(x['moved_after'] for x in router)} |",
        ]
    flood = results.get("flood")
    if flood:
        q, f = flood["quiet"], flood["flood"]
        lines += [
            "",
            f"| garbage flood ({flood['garbage_sent']} at {flood['rate_hz']:.0f}/s) | valid sent | lost "
            "| answer p50 (ms) | answer p99 (ms) |",
            "|---|---|---|---|---|",
            f"| without | {q['sent']} | {q['lost']} | {q.get('p50_ms', '-')} | {q.get('p99_ms', '-')} |",
            f"| with | {f['sent']} | {f['lost']} | {f.get('p50_ms', '-')} | {f.get('p99_ms', '-')} |",
        ]
    poison = results.get("poison")
    if poison:
        lines += [
            "",
            f"| poison ({poison['messages']} messages on {poison['keys']} keys, "
            f"{poison['floods']} floods) | alive "
            "| tracebacks | RSS base (MB) | RSS after each flood (MB) | peak (MB) "
            "| own heap (RssAnon) base; after each flood (MB) "
            "| shared memory (RssShmem) after each flood (MB) |",
            "|---|---|---|---|---|---|---|---|",
        ]

        def row(xs: list[float]) -> str:
            return ", ".join(f"{x:.0f}" for x in xs)

        for n, alive in poison["alive"].items():
            lines.append(
                f"| {n} | {'yes' if alive else 'NO'} | {poison['tracebacks'][n]} "
                f"| {poison['rss_base_mb'][n]:.0f} | {row(poison['rss_after_floods_mb'][n])} "
                f"| {poison['rss_peak_mb'].get(n, 0):.0f} "
                f"| {poison['anon_base_mb'][n]:.0f}; {row(poison['anon_after_floods_mb'][n])} "
                f"| {row(poison['shmem_after_floods_mb'][n])} |"
            )
    return "\n".join(lines)


def run_pilot_faults(trials: int, topologies: list[str], logdir: Path) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for topo in topologies:
        procs = Procs(logdir)
        rig = start_rig(procs, topo)
        try:
            for fault in ("kill9", "stop"):
                for frozen in (False, True):
                    name = f"{fault}/{topo}/{'yes' if frozen else 'no'}"
                    for i in range(trials):
                        row = pilot_fault(rig, fault, frozen)
                        print(f"{name} #{i + 1}: {row}  (load {load()})", flush=True)
                        out.setdefault(name, []).append(row)
        finally:
            rig.close()
    return out


def run_router(trials: int, logdir: Path) -> list[dict[str, Any]]:
    procs = Procs(logdir)
    rig = start_rig(procs, "router")
    rows = []
    try:
        for i in range(trials):
            pilot = rig.fly_until_moving()
            try:
                row = router_outage(rig, pilot)
            finally:
                end_pilot(pilot)
            print(f"router #{i + 1}: {row}  (load {load()})", flush=True)
            rows.append(row)
    finally:
        rig.close()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10, help="trials per case (default: 10)")
    ap.add_argument(
        "--scenarios",
        default="pilot,router,flood,poison",
        help="comma-separated: pilot, router, flood, poison (default: all)",
    )
    ap.add_argument("--topologies", default="p2p,router", help="for the pilot faults: p2p, router")
    ap.add_argument("--floods", type=int, default=3, help="poison floods, one after another (default: 3)")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "chaos", help="where to write")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--listen", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=2000.0, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=10.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "router":
        return router_main(args.listen)
    if args.role == "flood":
        return flood_main(args.listen, args.rate, args.seconds)
    scenarios = [s for s in args.scenarios.split(",") if s]
    bad = set(scenarios) - {"pilot", "router", "flood", "poison"}
    if bad or args.trials < 1 or args.floods < 1:
        ap.error(f"unknown scenario(s) {sorted(bad)}" if bad else "--trials and --floods must be >= 1")
    logdir = Path(tempfile.mkdtemp(prefix="chaos-logs-"))
    cmd = "bench/chaos.py " + " ".join(sys.argv[1:])
    results: dict[str, Any] = {"command": cmd, "load_start": load(), "logs": str(logdir)}
    t0 = time.monotonic()
    if "pilot" in scenarios:
        results["pilot"] = run_pilot_faults(args.trials, args.topologies.split(","), logdir)
    if "router" in scenarios:
        results["router"] = run_router(args.trials, logdir)
    if "flood" in scenarios:
        rig = start_rig(Procs(logdir), "p2p")
        try:
            results["flood"] = command_flood(rig)
        finally:
            rig.close()
        print(f"flood: {results['flood']}  (load {load()})", flush=True)
    if "poison" in scenarios:
        rig = start_rig(Procs(logdir), "p2p")
        try:
            results["poison"] = poison_floods(rig, floods=args.floods)
        finally:
            rig.close()
        print(f"poison: {results['poison']}  (load {load()})", flush=True)
    results["load_end"] = load()
    results["wall_s"] = round(time.monotonic() - t0, 1)
    text = table(results)
    print(text)
    print(f"load average (1/5/15 min): start {results['load_start']}, end {results['load_end']}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "chaos.json").write_text(json.dumps(results, indent=1) + "\n")
    (args.out / "chaos.md").write_text(
        f"# Chaos bench\n\n`{cmd}` ({results['wall_s']} s; load average start {results['load_start']}, "
        f"end {results['load_end']}; 2-core shared machine)\n\n{text}\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
