"""Edge fault figures (issue 14, item 6): video stalls, an edge killed in flight, a lossy Tello link.

- ``--video N``: N video stalls of the Tello emulator while its state goes on (half of them stop
  for 2.5 s, half until ``streamon`` is re-sent): the time from the stream's return to the edge's
  next decoded frame, the edge's restarts, and the longest gap in state meanwhile. The emulator
  and the edge run in this process on real UDP (the emulator at 30 fps, a keyframe a second).
- ``--takeover N``: real processes (``python -m sim --tello --tello-world open``, ``python -m
  edge``, a Zenoh router made of this process's session, a pilot's heartbeat and token): take
  off, turn on held sticks, ``kill -9`` the edge, start a new one 1 s later; the time from its
  start to its first state saying ``flying``, to its ``airborne`` event, and to the held turn
  stopped; the emulator's ground truth says whether the drone ever landed.
- ``--lossy N``: N moves (``cw``) over a UDP proxy that drops ``--loss`` of every datagram on
  the command link, both ways, and delays each by 0..``--jitter-ms``: how many moves left the
  edge more than once, reached the drone more than once, and how they were answered.

    .venv/bin/python bench/edge_faults.py --video 10 --takeover 5 --lossy 20

The machine is shared: the load average is printed beside the figures.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402

from edge.failsafe import FailsafeConfig  # noqa: E402
from edge.relay import Edge, EdgeConfig  # noqa: E402
from edge.tello import TelloConfig  # noqa: E402
from shared.keys import Keyspace  # noqa: E402
from shared.messages import (  # noqa: E402
    Event,
    Heartbeat,
    MoveCmd,
    RcCmd,
    Sequencer,
    State,
    TakeoffCmd,
    Truth,
    decode,
    encode,
    now_ns,
)
from shared.tello_link import TelloPorts  # noqa: E402
from shared.transport import ZenohOptions, declare_alive, free_port, open_session, wait_until  # noqa: E402
from sim.tello import EmulatorConfig, OpenSpace, TelloEmulator, pattern_renderer  # noqa: E402
from sim.vehicle import Vehicle  # noqa: E402
from tests.edge.udp_proxy import LossyProxy  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


class Bus:
    """A Zenoh session that commands one vehicle as a pilot would and records its events/state."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        self.session, self.keys = session, keys
        self.seq, self.hb_seq = Sequencer(), Sequencer()
        self.events: list[Event] = []
        self.states: list[tuple[float, State]] = []
        self.truth: list[tuple[float, Truth]] = []
        self._lock = threading.Lock()
        self._cmd = session.declare_publisher(
            keys.cmd("pilot"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._hb = session.declare_publisher(keys.heartbeat())
        self._subs = [
            session.declare_subscriber(keys.event_any(), self._on_event),
            session.declare_subscriber(keys.state(), self._on_state),
            session.declare_subscriber(keys.truth_pose(), self._on_truth),
        ]
        self._token = declare_alive(session, keys, "pilot")
        self._stop = threading.Event()
        threading.Thread(target=self._beat, daemon=True).start()

    def _beat(self) -> None:
        while not self._stop.wait(0.1):
            self._hb.put(encode(self.hb_seq.stamp(Heartbeat())))

    def _on_event(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.events.append(decode(s.payload.to_bytes(), Event))

    def _on_state(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.states.append((time.monotonic(), decode(s.payload.to_bytes(), State)))

    def _on_truth(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.truth.append((time.monotonic(), decode(s.payload.to_bytes(), Truth)))

    def send(self, cmd: Any) -> Any:
        cmd.session = "bench"
        self._cmd.put(encode(self.seq.stamp(cmd)))
        return cmd

    def event(self, code: str, since_ns: int, text: str = "") -> Event | None:
        with self._lock:
            return next(
                (e for e in self.events if e.stamp_ns >= since_ns and e.code == code and text in e.text), None
            )

    def answer(self, cmd: Any, codes: tuple[str, ...]) -> Event | None:
        with self._lock:
            return next((e for e in self.events if e.code in codes and e.answers(cmd, "pilot")), None)

    def yaw_rate(self, window_s: float = 0.6) -> float:
        t_end = time.monotonic()
        with self._lock:
            pts = [t for at, t in self.truth if at >= t_end - window_s]
        if len(pts) < 2:
            return float("nan")
        return abs((pts[-1].yaw_deg - pts[0].yaw_deg + 180.0) % 360.0 - 180.0) / window_s

    def close(self) -> None:
        self._stop.set()
        self._token.undeclare()
        for s in self._subs:
            s.undeclare()


@dataclass
class InProcessRig:
    """An emulator and an edge in this process, on one Zenoh session, with a bench bus."""

    session: zenoh.Session
    bus: Bus
    edge: Edge
    emu: TelloEmulator
    veh: Vehicle
    stop: threading.Event

    def close(self) -> None:
        self.stop.set()
        self.edge.close()
        self.emu.stop()
        self.bus.close()
        self.session.close()


def in_process_rig(vehicle: str, fps: float, cmd_link: Any = None) -> InProcessRig:
    """``cmd_link(port) -> port``: what the edge's commands go through (a lossy proxy)."""
    session = open_session(ZenohOptions(multicast=False))
    keys = Keyspace(vehicle=vehicle)
    bus = Bus(session, keys)
    ports = TelloPorts.free()
    veh = Vehicle(OpenSpace())
    emu = TelloEmulator(
        veh,
        pattern_renderer(veh, (160, 120)),
        EmulatorConfig(
            cmd_port=ports.cmd, state_port=ports.state, video_port=ports.video, bind_ip="127.0.0.1",
            render_size=(160, 120), fps=fps, render_fps=15.0,
        ),
    ).start()  # fmt: skip
    cmd_port = cmd_link(ports.cmd) if cmd_link is not None else ports.cmd
    tello = TelloConfig(ip="127.0.0.1", cmd_port=cmd_port, state_port=ports.state, video_port=ports.video)
    edge = Edge(
        session, keys, EdgeConfig(tello=tello, failsafe=FailsafeConfig(), bind_ip="127.0.0.1")
    ).start()
    stop = threading.Event()
    threading.Thread(target=edge.run, args=(stop,), daemon=True).start()
    return InProcessRig(session, bus, edge, emu, veh, stop)


def _answered(bus: Bus, cmd: Any) -> bool:
    return bus.answer(cmd, ("completed", "interrupted", "refused")) is not None


def _newer(rx: Any, t: float) -> bool:
    return bool(rx.last_frame_monotonic > t)


def bench_video(n: int) -> None:
    rig = in_process_rig("benchvideo", fps=30.0)
    edge, emu = rig.edge, rig.emu
    state_times: list[float] = []
    edge.state_rx.callbacks.append(lambda _f, now: state_times.append(now))
    backs: dict[str, list[float]] = {"2.5 s": [], "until streamon": []}
    gaps: list[float] = []
    restarts: list[int] = []
    failed = 0
    try:
        assert wait_until(lambda: edge.frames_published > 10, 20.0), "no video"
        rx = edge.video_rx
        assert rx is not None
        for i in range(n):
            kind = "2.5 s" if i % 2 == 0 else "until streamon"
            r0, t0 = edge.video_restarts, time.monotonic()
            emu.stall_video(2.5 if i % 2 == 0 else None)
            ok = wait_until(lambda: emu.video_stalls[-1][1] is not None, 15.0)
            resumed = emu.video_stalls[-1][1] or 0.0
            ok = ok and wait_until(functools.partial(_newer, rx, resumed), 10.0)
            if not ok:
                failed += 1
                continue
            backs[kind].append(rx.last_frame_monotonic - resumed)
            restarts.append(edge.video_restarts - r0)
            ts = [t for t in state_times if t >= t0]
            gaps.append(max(b - a for a, b in itertools.pairwise(ts)))
            time.sleep(1.0)
    finally:
        rig.close()
    print(f"video stalls: {n} trials ({failed} without recovery)")
    for kind, xs in backs.items():
        if xs:
            print(
                f"  stall {kind}: video back after the stream resumed: p50 {pct(xs, 50):.2f} s, "
                f"max {max(xs):.2f} s (n={len(xs)})"
            )
    print(f"  restarts per stall: {min(restarts, default=0)}..{max(restarts, default=0)}; longest state gap "
          f"{max(gaps, default=float('nan')):.2f} s")  # fmt: skip


def _takeover_trial(
    router: zenoh.Session, flags: list[str], logs: Path, trial: int
) -> tuple[dict[str, float], bool]:
    """One flight: take off, held turn, kill -9, new edge. Returns the timings and whether it landed."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    ports = TelloPorts.free()
    tello = ports.flags()
    edge_args = [
        sys.executable,
        "-m",
        "edge",
        "--tello-ip",
        "127.0.0.1",
        "--bind-ip",
        "127.0.0.1",
        *tello,
        *flags,
    ]
    emu_args = [
        sys.executable, "-m", "sim", "--tello", "--tello-world", "open", "--tello-bind", "127.0.0.1",
        "--publish-truth", "--tello-render-size", "160x120", *tello, *flags,
    ]  # fmt: skip
    procs: list[subprocess.Popen[bytes]] = []

    def start(args: list[str], name: str) -> subprocess.Popen[bytes]:
        out = open(logs / f"{name}-{trial}.log", "wb")  # noqa: SIM115 - lives as long as the process
        p = subprocess.Popen(args, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, env=env)
        procs.append(p)
        return p

    bus = Bus(router, Keyspace())
    try:
        start(emu_args, "emulator")
        edge1 = start(edge_args, "edge1")
        t0 = now_ns()
        assert wait_until(lambda: bus.event("link_up", t0, "SDK mode") is not None, 60.0), "no SDK mode"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # refused (pre-flight) until the first video frame
            up = bus.send(TakeoffCmd())
            wait_until(functools.partial(_answered, bus, up), 30.0)
            if bus.answer(up, ("completed",)) is not None:
                break
            time.sleep(0.5)
        assert wait_until(lambda: bool(bus.states) and bus.states[-1][1].flying, 10.0), "no takeoff"
        took_off = time.monotonic()
        bus.send(RcCmd(yaw=60, ttl_ms=1000))
        assert wait_until(lambda: bus.yaw_rate() > 20, 5.0)
        edge1.send_signal(signal.SIGKILL)
        edge1.wait(5)
        time.sleep(1.0)
        t_start, t_ns = time.monotonic(), now_ns()
        start(edge_args, "edge2")

        def flying_at() -> float | None:
            with bus._lock:
                return next((at for at, st in bus.states if at >= t_start and st.flying), None)

        assert wait_until(lambda: flying_at() is not None, 30.0), "the new edge never said flying"
        assert wait_until(lambda: bus.event("airborne", t_ns) is not None, 5.0)
        ev = bus.event("airborne", t_ns)
        assert ev is not None
        assert wait_until(lambda: bus.yaw_rate(0.4) < 5, 5.0), "held turn not stopped"
        stopped_at = time.monotonic()
        turn = bus.send(MoveCmd(op="cw", deg=30))
        assert wait_until(lambda: bus.answer(turn, ("completed",)) is not None, 15.0), "move not flown"
        with bus._lock:
            landed = not all(t.flying for at, t in bus.truth if at >= took_off + 1.0)
        return {
            "flying": (flying_at() or 0.0) - t_start,
            "airborne": (ev.stamp_ns - t_ns) / 1e9,
            "stopped": stopped_at - t_start,
            "move_done": time.monotonic() - t_start,
        }, landed
    finally:
        bus.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()


def bench_takeover(n: int) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", listen=[ep], multicast=False))
    flags = ["--no-multicast", "--connect", ep]
    logs = Path(tempfile.mkdtemp(prefix="edge-faults-"))
    rows: list[dict[str, float]] = []
    landed = 0
    for trial in range(n):
        row, down = _takeover_trial(router, flags, logs, trial)
        rows.append(row)
        landed += down
    router.close()
    print(f"takeover after kill -9 in flight: {len(rows)}/{n} trials; the drone landed in {landed}")
    for k, what in (
        ("flying", "new edge start -> its state says flying"),
        ("airborne", "-> airborne event"),
        ("stopped", "-> held turn stopped (truth < 5 deg/s)"),
        ("move_done", "-> a pilot's cw 30 completed"),
    ):
        xs = [r[k] for r in rows]
        print(f"  {what}: p50 {pct(xs, 50):.2f} s, max {max(xs, default=float('nan')):.2f} s")
    print(f"  logs: {logs}")


def bench_lossy(n: int, loss: float, jitter_ms: float) -> None:
    proxies: list[LossyProxy] = []

    def link(port: int) -> int:
        px = LossyProxy(("127.0.0.1", port), loss=loss, jitter_s=jitter_ms / 1000.0, seed=1)
        proxies.append(px)
        return px.port

    rig = in_process_rig("benchlossy", fps=15.0, cmd_link=link)
    edge, veh, bus = rig.edge, rig.veh, rig.bus
    px = proxies[0]
    answers: dict[str, int] = {}
    try:
        assert wait_until(lambda: edge._sdk_ready.is_set() and not edge.preflight(), 60.0), edge.preflight()
        while not veh.flying:
            up = bus.send(TakeoffCmd())
            wait_until(functools.partial(_answered, bus, up), 30.0)
            wait_until(lambda: veh.flying, 3.0)
        for i in range(n):
            move = bus.send(MoveCmd(op="cw" if i % 2 == 0 else "ccw", deg=20 + i))
            wait_until(functools.partial(_answered, bus, move), 20.0)
            ans = bus.answer(move, ("completed", "interrupted", "refused"))
            key = "no answer" if ans is None else f"{ans.code}" + (f" ({ans.cause})" if ans.cause else "")
            answers[key] = answers.get(key, 0) + 1
    finally:
        rig.close()
        for x in proxies:
            x.close()
    texts = [f"{'cw' if i % 2 == 0 else 'ccw'} {20 + i}" for i in range(n)]
    sent_twice = sum(1 for t in texts if px.sent_up(t) > 1)
    reached_twice = sum(1 for t in texts if px.delivered_up(t) > 1)
    lost_cmd = sum(1 for t in texts if px.delivered_up(t) == 0)
    down = [c for c in px.crossings if c.direction == "down"]
    print(
        f"lossy link: {n} moves, {loss:.0%} loss both ways, 0-{jitter_ms:g} ms jitter; datagrams "
        f"{len(px.crossings)} ({sum(not c.delivered for c in px.crossings)} dropped, {len(down)} replies)"
    )
    print(
        f"  moves sent more than once: {sent_twice}; reached the drone more than once: {reached_twice}; "
        f"command lost: {lost_cmd}; answers: {answers}; client timeouts {edge.client.timeouts}, "
        f"stray replies discarded {edge.client.stray_replies}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--video", type=int, default=0, help="video stall trials")
    ap.add_argument("--takeover", type=int, default=0, help="kill -9 in flight + restart trials")
    ap.add_argument("--lossy", type=int, default=0, help="moves over the lossy command link")
    ap.add_argument("--loss", type=float, default=0.2, help="drop probability per datagram (0..1)")
    ap.add_argument("--jitter-ms", type=float, default=40.0, help="uniform delay 0..this per datagram")
    args = ap.parse_args()
    if not (args.video or args.takeover or args.lossy):
        ap.error("nothing to measure: give --video, --takeover and/or --lossy")
    if not 0.0 <= args.loss < 1.0:
        ap.error("--loss must be in 0..1")
    la = os.getloadavg()
    print(f"load: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} ({os.cpu_count()} cores)")
    if args.video:
        bench_video(args.video)
    if args.lossy:
        bench_lossy(args.lossy, args.loss, args.jitter_ms)
    if args.takeover:
        bench_takeover(args.takeover)
    return 0


if __name__ == "__main__":
    sys.exit(main())
