"""``gcs fly`` as a real process against a test-side vehicle on real Zenoh: each hover trigger.

The vehicle here is a small kinematic fake (real Zenoh session, real JPEG frames, real ``State``
messages, a ``sim`` liveliness token, truth depth for the ``sim-truth`` backend) so that each
trigger can be pulled on purpose: frames stop, collision, vehicle gone, operator take-over,
corrupt frames. One pilot process serves the whole module (torch import and start-up are slow
on this 2-core machine); each test leaves the vehicle healthy and flying for the next.
"""

from __future__ import annotations

import io
import json
import math
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from gcs.depth.sim_truth import SimTruthBackend
from gcs.pilot.heuristic import HeuristicPolicy
from gcs.pilot.loop import Pilot, PilotConfig
from shared.camera import encode_jpeg
from shared.events import Note
from shared.keys import Keyspace
from shared.messages import (
    Decision,
    Event,
    GoCmd,
    Heartbeat,
    MessageError,
    MoveCmd,
    RcCmd,
    ReleaseCmd,
    Sequencer,
    State,
    StopCmd,
    decode,
    decode_command,
    encode,
    event_of,
)
from shared.transport import ZenohOptions, declare_alive, open_session, wait_matching, wait_until
from tests.conftest import Procs, free_port, reliable_publisher, zenoh_flags

VEHICLE = "fakeveh"


class FakeVehicle:
    """Kinematic vehicle on the shared keys: obeys takeoff/go/cw/ccw/stop/land/rc like the Tello."""

    def __init__(self, session: zenoh.Session, keys: Keyspace, fps: float = 15.0) -> None:
        self.s = session
        self.keys = keys
        self.fps = fps
        self.seq = Sequencer()
        self.lock = threading.Lock()
        self.flying = False
        self.x = self.y = 0.0
        self.z = 0.0
        self.yaw = 0.0
        self.vel = [0.0, 0.0, 0.0]
        self.yaw_rate = 0.0
        self.motion_until = 0.0
        self.target_z: float | None = None
        self.collided = False
        self.frames_on = True
        self.bad_frames: str | None = None
        #: Refuse this many take-offs, each with this cause (as the edge's preflight would).
        self.refuse_takeoffs = 0
        self.refusal_cause = "preflight"
        self.cmds: list[tuple[float, Any]] = []
        self.stop_ev = threading.Event()
        self.pub_cam = session.declare_publisher(keys.camera())
        self.pub_state = session.declare_publisher(keys.state())
        self.pub_event = session.declare_publisher(keys.event("sim"))
        self.pub_truth = session.declare_publisher(keys.truth_depth())
        self.sub = session.declare_subscriber(keys.cmd_any(), self._on_cmd)
        self.token: zenoh.LivelinessToken | None = declare_alive(session, keys, "sim")
        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
        self.jpeg = encode_jpeg(img)
        # A corridor: walls 1 m at the sides, far (8 m) in the middle: the free centre is ahead.
        d = np.full((48, 64), 8.0, dtype=np.float32)
        d[:, :16] = 1.0
        d[:, 48:] = 1.0
        buf = io.BytesIO()
        np.save(buf, d)
        self.truth = buf.getvalue()
        self.threads = [
            threading.Thread(target=f, daemon=True) for f in (self._physics, self._camera, self._state)
        ]
        for t in self.threads:
            t.start()

    # -- commands
    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except MessageError:
            return
        now = time.monotonic()
        self.cmds.append((now, cmd))
        cmd.source = self.keys.cmd_source(str(sample.key_expr))  # type: ignore[assignment]
        if cmd.KIND == "takeoff" and self.refuse_takeoffs > 0:
            self.refuse_takeoffs -= 1
            why = Note("refused", "takeoff refused: no video frame for 2.5 s", self.refusal_cause)  # type: ignore[arg-type]
            self.pub_event.put(encode(self.seq.stamp(event_of(why, "sim", cmd))))
            return
        with self.lock:
            if cmd.KIND == "takeoff":
                self.flying = True
                self.target_z = 0.8
            elif cmd.KIND == "land":
                self.target_z = 0.0
            elif cmd.KIND == "stop":
                self.vel = [0.0, 0.0, 0.0]
                self.yaw_rate = 0.0
                self.motion_until = 0.0
            elif isinstance(cmd, GoCmd) and self.flying:
                dist = math.hypot(cmd.x, cmd.y, cmd.z)
                dur = dist / cmd.speed
                self.vel = [cmd.x / dur, cmd.y / dur, cmd.z / dur]
                self.motion_until = now + dur
            elif isinstance(cmd, MoveCmd) and cmd.deg is not None and self.flying:
                rate = 120.0
                self.yaw_rate = rate if cmd.op == "cw" else -rate
                self.motion_until = now + cmd.deg / rate
            elif isinstance(cmd, RcCmd) and self.flying:
                self.vel = [float(cmd.fb), float(cmd.lr), float(cmd.ud)]
                self.yaw_rate = float(cmd.yaw)
                self.motion_until = now + (cmd.ttl_ms or 500) / 1000.0

    def _physics(self) -> None:
        dt = 0.02
        while not self.stop_ev.wait(dt):
            with self.lock:
                now = time.monotonic()
                if now >= self.motion_until:
                    self.vel = [0.0, 0.0, 0.0]
                    self.yaw_rate = 0.0
                if self.target_z is not None:
                    dz = self.target_z - self.z
                    step = math.copysign(min(abs(dz), 1.0 * dt), dz)
                    self.z += step
                    self.vel[2] = step / dt * 100.0 if abs(dz) > 1e-3 else self.vel[2]
                    if abs(dz) <= 1e-3:
                        if self.target_z == 0.0:
                            self.flying = False
                        self.target_z = None
                        self.vel[2] = 0.0
                yaw = math.radians(self.yaw)
                fx, fy = self.vel[0] / 100.0, self.vel[1] / 100.0
                # Body x forward, y left; world yaw is clockwise-positive, so left is -90 deg.
                self.x += (fx * math.cos(yaw) + fy * math.sin(yaw)) * dt
                self.y += (-fx * math.sin(yaw) + fy * math.cos(yaw)) * dt
                if self.target_z is None:
                    self.z += self.vel[2] / 100.0 * dt
                self.yaw = (self.yaw + self.yaw_rate * dt + 180.0) % 360.0 - 180.0

    def _camera(self) -> None:
        big = b"\xff\xd8" + b"\x00" * (5 * 1024 * 1024)
        gray = encode_jpeg(np.zeros((96, 128, 3), np.uint8))
        while not self.stop_ev.wait(1.0 / self.fps):
            if not self.frames_on:
                continue
            seq = self.seq.next()
            head: dict[str, Any] = {
                "v": 1,
                "seq": seq,
                "stamp_ns": time.time_ns(),
                "width": 128,
                "height": 96,
            }
            payload = self.jpeg
            if self.bad_frames == "corrupt":
                payload = b"\xff\xd8 not a jpeg at all"
            elif self.bad_frames == "wrong_size":
                head["width"] = 640
            elif self.bad_frames == "huge":
                payload = big
            elif self.bad_frames == "gray":
                payload = gray
            self.pub_truth.put(self.truth)
            self.pub_cam.put(payload, encoding=zenoh.Encoding.IMAGE_JPEG, attachment=json.dumps(head))

    def _state(self) -> None:
        while not self.stop_ev.wait(0.05):
            with self.lock:
                st = State(
                    flying=self.flying,
                    battery_pct=90.0,
                    height_cm=self.z * 100.0,
                    yaw_deg=self.yaw,
                    pitch_deg=0.0,
                    roll_deg=0.0,
                    vel_cm_s=[float(v) for v in self.vel],
                    tof_cm=self.z * 100.0,
                    pose_m=[self.x, self.y, self.z],
                    collided=self.collided,
                )
            self.pub_state.put(encode(self.seq.stamp(st)))

    # -- levers
    def collide(self) -> None:
        with self.lock:
            self.collided = True
            self.vel = [0.0, 0.0, 0.0]
        self.pub_event.put(encode(self.seq.stamp(Event(code="collision", text="test wall", origin="sim"))))

    def go_away(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def come_back(self) -> None:
        if self.token is None:
            self.token = declare_alive(self.s, self.keys, "sim")

    def close(self) -> None:
        self.stop_ev.set()
        for t in self.threads:
            t.join(2)
        self.go_away()
        self.sub.undeclare()


@dataclass
class Recorder:
    """Everything the pilot publishes, with arrival times."""

    cmds: list[tuple[float, Any]] = field(default_factory=list)
    events: list[tuple[float, Event]] = field(default_factory=list)
    decisions: list[tuple[float, Decision]] = field(default_factory=list)
    beats: list[float] = field(default_factory=list)
    depth: list[bytes] = field(default_factory=list)

    def attach(self, s: zenoh.Session, keys: Keyspace) -> list[Any]:
        def on_cmd(x: zenoh.Sample) -> None:
            self.cmds.append((time.monotonic(), decode_command(x.payload.to_bytes())))

        return [
            s.declare_subscriber(keys.cmd("pilot"), on_cmd),
            s.declare_subscriber(
                keys.event_any(),
                lambda x: self.events.append((time.monotonic(), decode(x.payload.to_bytes(), Event))),
            ),
            s.declare_subscriber(
                keys.decision(),
                lambda x: self.decisions.append((time.monotonic(), decode(x.payload.to_bytes(), Decision))),
            ),
            s.declare_subscriber(
                keys.heartbeat(),
                self._on_beat,
            ),
            s.declare_subscriber(keys.depth(), lambda x: self.depth.append(x.payload.to_bytes())),
        ]

    def _on_beat(self, x: zenoh.Sample) -> None:
        decode(x.payload.to_bytes(), Heartbeat)  # each beat must be a valid Heartbeat
        self.beats.append(time.monotonic())

    def motion_after(self, t: float) -> list[Any]:
        return [
            c for at, c in list(self.cmds) if at > t and c.KIND in ("go", "move", "rc") and not _zero_rc(c)
        ]

    def hover_event(self, reason: str, after: float) -> Event | None:
        for at, e in list(self.events):
            if at > after and e.origin == "pilot" and e.code == "pilot_hold" and e.text.startswith(reason):
                return e
        return None

    def resumed_after(self, t: float) -> bool:
        return any(
            at > t and e.code == "pilot_resume" and e.text.startswith("resuming")
            for at, e in list(self.events)
        )

    def stop_after(self, t: float) -> bool:
        return any(at > t and c.KIND == "stop" for at, c in list(self.cmds))


def _zero_rc(c: Any) -> bool:
    return isinstance(c, RcCmd) and c.is_zero()


@dataclass
class Flight:
    vehicle: FakeVehicle
    rec: Recorder
    pilot: subprocess.Popen[bytes]
    out: Path
    session: zenoh.Session
    keys: Keyspace
    #: The hold reasons the tests have caused so far, and the bad-frame drop kinds they sent:
    #: what the flight summary must show at the end, whichever tests ran before (or none).
    triggered: set[str] = field(default_factory=set)
    bad_kinds: set[str] = field(default_factory=set)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Flight]:
    tmp = tmp_path_factory.mktemp("fly")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keyspace(vehicle=VEHICLE)
    session = open_session(ZenohOptions(listen=[endpoint], multicast=False))
    rec = Recorder()
    subs = rec.attach(session, keys)
    vehicle = FakeVehicle(session, keys)
    procs = Procs(tmp)
    out = tmp / "out"
    pilot = procs.start(
        "-m", "gcs", "fly", "--policy", "heuristic", "--depth", "sim-truth", "--takeoff", "--out", str(out),
        # The reflex's memory on: its bookkeeping runs through every hold these tests cause.
        "--reflex-memory-frames", "2",
        "--vehicle", VEHICLE, *zenoh_flags(endpoint, listen=False),
        name="pilot",
    )  # fmt: skip
    try:
        ok = wait_until(lambda: len(rec.motion_after(0)) >= 2 or pilot.poll() is not None, 90)
        assert ok and pilot.poll() is None, Procs.output(pilot)
        yield Flight(vehicle, rec, pilot, out, session, keys)
    finally:
        procs.stop_all()
        vehicle.close()
        for s in subs:
            s.undeclare()
        session.close()


def _flying_again(f: Flight, t: float, timeout: float = 15.0) -> None:
    assert wait_until(lambda: f.rec.resumed_after(t), timeout), Procs.output(f.pilot)[-3000:]
    t_res = time.monotonic()
    assert wait_until(lambda: len(f.rec.motion_after(t_res)) >= 1, timeout), Procs.output(f.pilot)[-3000:]


def test_commands_decisions_heartbeat(flight: Flight) -> None:
    f = flight
    assert wait_until(lambda: len(f.rec.decisions) >= 3, 20)
    _, d = f.rec.decisions[-1]
    assert len(d.probs) == 49 and abs(sum(d.probs) - 1.0) < 1e-3
    assert 0 <= d.action < 49
    for k in ("decode", "depth", "view", "policy", "total"):
        assert k in d.latency_ms and d.latency_ms[k] >= 0
    assert d.policy == "heuristic"
    # The corridor's free centre is straight ahead: the heuristic flies the middle column.
    assert d.action % 7 == 3
    assert f.rec.depth and f.rec.depth[-1][:8] == b"\x89PNG\r\n\x1a\n"
    # Heartbeats >= 5 Hz over the last two seconds.
    t0 = time.monotonic()
    assert wait_until(lambda: time.monotonic() - t0 > 2.0, 3)
    recent = [b for b in f.rec.beats if b > t0]
    assert len(recent) >= 10, len(recent)
    # The vehicle really moved forward (x grows with yaw ~0).
    assert wait_until(lambda: f.vehicle.x > 0.5, 20), f.vehicle.x


def test_hover_when_frames_stop(flight: Flight) -> None:
    f = flight
    t = time.monotonic()
    f.vehicle.frames_on = False
    f.triggered.add("no_frame")
    try:
        assert wait_until(lambda: f.rec.hover_event("no_frame", t) is not None, 5), Procs.output(f.pilot)[
            -2000:
        ]
        assert wait_until(lambda: f.rec.stop_after(t), 2)
        t_hold = time.monotonic()
        # While frames are off, nothing moves the vehicle.
        assert wait_until(lambda: time.monotonic() - t_hold > 1.0, 2)
        assert f.rec.motion_after(t_hold + 0.1) == []
    finally:
        f.vehicle.frames_on = True
    _flying_again(f, t)


def test_hover_on_collision(flight: Flight) -> None:
    f = flight
    t = time.monotonic()
    f.vehicle.collide()
    f.triggered.add("collision")
    assert wait_until(lambda: f.rec.hover_event("collision", t) is not None, 5), Procs.output(f.pilot)[-2000:]
    assert f.rec.stop_after(t)
    t_hold = time.monotonic()
    assert wait_until(lambda: time.monotonic() - t_hold > 0.8, 2)
    assert f.rec.motion_after(t_hold + 0.1) == []
    with f.vehicle.lock:
        f.vehicle.collided = False
    _flying_again(f, t)


def test_hover_when_vehicle_gone(flight: Flight) -> None:
    f = flight
    t = time.monotonic()
    f.vehicle.go_away()
    f.triggered.add("vehicle_gone")
    try:
        assert wait_until(lambda: f.rec.hover_event("vehicle_gone", t) is not None, 5), Procs.output(f.pilot)[
            -2000:
        ]
        t_hold = time.monotonic()
        assert wait_until(lambda: time.monotonic() - t_hold > 0.8, 2)
        assert f.rec.motion_after(t_hold + 0.1) == []
    finally:
        f.vehicle.come_back()
    _flying_again(f, t)


def test_operator_takes_over_and_releases(flight: Flight) -> None:
    f = flight
    pub = reliable_publisher(f.session, f.keys.cmd("operator"))
    assert wait_matching(pub, 10)
    seq = Sequencer(start=1000)
    t = time.monotonic()
    pub.put(encode(seq.stamp(StopCmd())))
    f.triggered.add("operator")
    assert wait_until(lambda: f.rec.hover_event("operator", t) is not None, 5), Procs.output(f.pilot)[-2000:]
    t_hold = time.monotonic()
    assert wait_until(lambda: time.monotonic() - t_hold > 1.5, 3)
    assert f.rec.motion_after(t_hold + 0.1) == []
    pub.put(encode(seq.stamp(ReleaseCmd())))
    _flying_again(f, t)
    pub.undeclare()


@pytest.mark.parametrize("kind", ["corrupt", "wrong_size", "huge", "gray"])
def test_bad_frames_are_dropped_and_flight_continues(flight: Flight, kind: str) -> None:
    f = flight
    n0 = len(f.rec.decisions)
    f.vehicle.bad_frames = kind
    if kind != "gray":
        f.triggered.add("bad_frames")
        f.bad_kinds.add({"corrupt": "corrupt_jpeg", "wrong_size": "wrong_size", "huge": "too_large"}[kind])
    t = time.monotonic()
    try:
        if kind == "gray":
            # A grayscale frame is usable (expanded to RGB): decisions keep coming.
            assert wait_until(lambda: len(f.rec.decisions) > n0 + 1, 10)
        else:
            # Nothing usable for 0.5 s: the pilot holds and says why; it is still alive.
            assert wait_until(lambda: f.rec.hover_event("bad_frames", t) is not None, 5), Procs.output(
                f.pilot
            )[-2000:]
            assert f.pilot.poll() is None
    finally:
        f.vehicle.bad_frames = None
    if kind != "gray":
        _flying_again(f, t)


def test_sigterm_lands_and_writes_summary(flight: Flight) -> None:
    f = flight
    f.pilot.send_signal(signal.SIGTERM)
    f.pilot.wait(30)
    out = Procs.output(f.pilot)
    assert f.pilot.returncode == 0, out[-3000:]
    assert any(c.KIND == "land" for _, c in f.rec.cmds)
    assert wait_until(lambda: not f.vehicle.flying, 5)
    s = json.loads((f.out / "flight_summary.json").read_text())
    assert s["landed"] is True and s["took_off"] is True
    assert s["exit_reason"] == "signal"
    # The fixture flew at least two moves before any test ran.
    assert s["distance_m"] > 0.2 and s["progress_m"] > 0.1
    # Whatever the other tests did to this flight (nothing when this test runs alone) is counted.
    assert s["collisions"] >= ("collision" in f.triggered)
    assert s["frames"]["dropped_bad"] >= len(f.bad_kinds)
    for kind in f.bad_kinds:
        assert s["frames"]["dropped_by_kind"].get(kind, 0) > 0, s["frames"]
    assert s["latency_ms"]["total"]["p50"] is not None
    reasons = {h["reason"] for h in s["holds"]}
    assert f.triggered <= reasons, (f.triggered, reasons)
    assert (f.out / "flight_path.png").stat().st_size > 1000


def test_rc_mode_hovers_with_a_zero_rc_when_frames_stop(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keyspace(vehicle="fakerc")
    session = open_session(ZenohOptions(listen=[endpoint], multicast=False))
    rec = Recorder()
    subs = rec.attach(session, keys)
    vehicle = FakeVehicle(session, keys)
    procs = Procs(tmp_path)
    try:
        pilot = procs.start(
            "-m", "gcs", "fly", "--policy", "heuristic", "--depth", "sim-truth", "--takeoff", "--mode", "rc",
            "--vehicle", keys.vehicle, *zenoh_flags(endpoint, listen=False), name="pilot",
        )  # fmt: skip
        assert wait_until(lambda: len(rec.motion_after(0)) >= 3 or pilot.poll() is not None, 90)
        assert pilot.poll() is None, Procs.output(pilot)[-3000:]
        assert all(c.ttl_ms == 750 for c in rec.motion_after(0))  # 1.5 x the 0.5 s period
        t = time.monotonic()
        vehicle.frames_on = False
        assert wait_until(lambda: rec.hover_event("no_frame", t) is not None, 5), Procs.output(pilot)[-2000:]
        zero = [c for at, c in rec.cmds if at > t and isinstance(c, RcCmd) and c.is_zero()]
        assert zero and zero[0].ttl_ms is not None
        assert wait_until(lambda: rec.stop_after(t), 2)
        t_hold = time.monotonic()
        assert wait_until(lambda: time.monotonic() - t_hold > 1.0, 2)
        assert rec.motion_after(t_hold + 0.1) == []
        vehicle.frames_on = True
        assert wait_until(lambda: len(rec.motion_after(t_hold + 0.1)) >= 1, 10)
    finally:
        procs.stop_all()
        vehicle.close()
        for s in subs:
            s.undeclare()
        session.close()


def _pilot_against(
    tmp_path: Path, vehicle_name: str, refusals: int, cause: str, *flags: str
) -> tuple[FakeVehicle, Any, Procs, zenoh.Session]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keyspace(vehicle=vehicle_name)
    session = open_session(ZenohOptions(listen=[endpoint], multicast=False))
    vehicle = FakeVehicle(session, keys)
    vehicle.refuse_takeoffs, vehicle.refusal_cause = refusals, cause
    procs = Procs(tmp_path)
    pilot = procs.start(
        "-m", "gcs", "fly", "--policy", "heuristic", "--depth", "sim-truth", "--takeoff",
        "--vehicle", keys.vehicle, *flags, *zenoh_flags(endpoint, listen=False), name="pilot",
    )  # fmt: skip
    return vehicle, pilot, procs, session


def _takeoffs(vehicle: FakeVehicle) -> int:
    return sum(1 for _, c in list(vehicle.cmds) if c.KIND == "takeoff")


@pytest.mark.timeout(120)
def test_a_takeoff_refused_by_the_preflight_is_asked_again(tmp_path: Path) -> None:
    # The edge refuses a take-off while video or state is a moment late (a loaded machine, the
    # stream starting): the pilot asks again instead of giving up on the first refusal.
    vehicle, pilot, procs, session = _pilot_against(tmp_path, "fakepre", 2, "preflight")
    try:
        assert wait_until(lambda: vehicle.flying or pilot.poll() is not None, 60), Procs.output(pilot)[-3000:]
        assert pilot.poll() is None and vehicle.flying, Procs.output(pilot)[-3000:]
        assert _takeoffs(vehicle) == 3 and vehicle.refuse_takeoffs == 0
        assert "take-off refused (preflight)" in Procs.output(pilot)
    finally:
        procs.stop_all()
        vehicle.close()
        session.close()


@pytest.mark.timeout(120)
def test_a_takeoff_refused_for_good_ends_the_flight_at_once_naming_why(tmp_path: Path) -> None:
    vehicle, pilot, procs, session = _pilot_against(tmp_path, "fakebat", 5, "battery")
    try:
        t0 = time.monotonic()
        assert Procs.wait_exit(pilot, 60) == 1, Procs.output(pilot)[-3000:]
        # At once, not after the 20 s take-off timeout; asked once.
        assert time.monotonic() - t0 < 45 and _takeoffs(vehicle) == 1 and not vehicle.flying
        assert "take-off refused by the vehicle (battery)" in Procs.output(pilot)
    finally:
        procs.stop_all()
        vehicle.close()
        session.close()


def test_heartbeat_is_withheld_while_the_loop_is_stalled(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = zenoh_pair
    keys = Keyspace(vehicle="hbstall")
    beats: list[float] = []
    sub = b.declare_subscriber(keys.heartbeat(), lambda x: beats.append(time.monotonic()))
    pilot = Pilot(a, keys, SimTruthBackend(), HeuristicPolicy(), PilotConfig(loop_stall_s=0.6))

    def ticked(pred: Callable[[], bool]) -> bool:
        pilot.tick()  # what the fly loop does on every pass
        return pred()

    try:
        pilot.start_heartbeat()
        t0 = time.monotonic()
        # Ticking: >= 5 Hz.
        assert wait_until(lambda: ticked(lambda: time.monotonic() - t0 > 1.0), 2)
        assert len([x for x in beats if x > t0]) >= 5
        # Not ticking (a hung loop): the heartbeat stops once the stall limit passes.
        t1 = time.monotonic()
        assert wait_until(lambda: time.monotonic() - t1 > 2.2, 3)
        late = [x for x in beats if x > t1 + 1.2]
        assert late == [], f"{len(late)} heartbeats while stalled"
        # Ticking again: it comes back.
        t2 = time.monotonic()
        assert wait_until(lambda: ticked(lambda: any(x > t2 for x in beats)), 2)
    finally:
        pilot.close()
        sub.undeclare()


# ---------------------------------------------------------------- the command line (FlyConfig)


def _fly_args(argv: list[str]) -> Any:
    import argparse

    from gcs.commands import fly

    parser = argparse.ArgumentParser()
    fly.add_arguments(parser)
    return parser.parse_args(argv)


@pytest.mark.timeout(60)
def test_fly_help_states_each_config_fields_default() -> None:
    from gcs.commands import fly
    from gcs.depth import PREFIX, DepthOptions
    from gcs.device import DeviceOptions
    from gcs.pilot.reflex import PREFIX as REFLEX_PREFIX
    from gcs.pilot.reflex import ReflexConfig
    from shared.grid import ActionGrid
    from tests.gcs.help_defaults import assert_help_states_defaults, help_lines

    assert assert_help_states_defaults(fly.add_arguments, fly.FlyConfig) == 15
    assert assert_help_states_defaults(fly.add_arguments, ReflexConfig, prefix=REFLEX_PREFIX) == 9
    assert assert_help_states_defaults(fly.add_arguments, DepthOptions, prefix=PREFIX) == 4
    assert assert_help_states_defaults(fly.add_arguments, DeviceOptions) == 1
    lines = help_lines(fly.add_arguments)
    # The defaults a person reads, and the code's (the shipped file, the grid's step, student depth).
    assert "(default: the shipped D-PPO policy models/policy/dppo.pt)" in lines["--policy"]
    assert fly.FlyConfig().policy == str(fly.DEFAULT_POLICY) and fly.DEFAULT_POLICY.is_file()
    assert fly.DEFAULT_POLICY.parts[-2:] == ("policy", "dppo.pt")
    assert f"(default: {ActionGrid().step_m})" in lines["--step-m"]
    assert "(default: student)" in lines["--depth"] and "(default: auto" in lines["--device"]
    # Nothing given: the dataclass's defaults, nested configs included.
    assert fly.FlyConfig.from_args(_fly_args([])) == fly.FlyConfig()


@pytest.mark.timeout(60)
def test_fly_flags_land_in_their_config_fields() -> None:
    from gcs.commands import fly

    cfg = fly.FlyConfig.from_args(
        _fly_args(
            ["--policy", "heuristic", "--mode", "rc", "--rc-period", "0.7", "--duration", "12",
             "--takeoff", "--out", "o", "--sample", "3", "--depth", "onnx", "--depth-model", "m.onnx",
             "--depth-size", "252", "--depth-engine", "onnxruntime", "--depth-bf16", "off", "--device", "cpu"]
        )
    )  # fmt: skip
    assert (cfg.policy, cfg.mode, cfg.rc_period) == ("heuristic", "rc", 0.7)
    assert (cfg.duration, cfg.takeoff) == (12.0, True)
    assert (cfg.out, cfg.sample, cfg.depth) == (Path("o"), 3, "onnx")
    d = cfg.depth_options
    assert (d.model, d.size, d.engine, d.bf16) == (Path("m.onnx"), 252, "onnxruntime", "off")
    assert cfg.device_options.device == "cpu"
    p = cfg.pilot_config(PilotConfig().rc_calibration)
    assert (p.mode, p.rc_period_s, p.duration_s, p.takeoff, p.out_dir) == ("rc", 0.7, 12.0, True, Path("o"))


@pytest.mark.timeout(120)
def test_an_rc_only_flag_in_step_mode_is_refused(caplog: pytest.LogCaptureFixture) -> None:
    """A new user's ``gcs fly --rc-period 5`` flew step mode as if the flag were never given."""
    from gcs.__main__ import main
    from gcs.commands import fly

    assert fly.rc_only_given(_fly_args(["--rc-period", "5"])) == ["--rc-period 5.0"]
    assert fly.rc_only_given(_fly_args(["--mode", "step"])) == []
    assert main(["fly", "--policy", "heuristic", "--rc-period", "5"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert errors == [
        "--rc-period 5.0: only --mode rc reads it (this flight is --mode step); add --mode rc or leave it out"
    ]
