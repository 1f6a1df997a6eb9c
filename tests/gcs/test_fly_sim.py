"""``python -m gcs fly`` and ``python -m sim`` as two real processes on real Zenoh (loopback).

Commands flow, the vehicle moves, decisions carry per-stage latencies, heartbeats arrive at
>= 5 Hz; in ``step`` mode (heuristic) and ``rc`` mode (a policy file); a mismatched policy is
refused at start. Depth is ``sim-truth`` (the simulator's ``--publish-depth``), so the test does
not depend on shipped student weights.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import torch
import zenoh

from gcs.policy.files import make_contract, save_policy
from gcs.policy.net import DPPONet
from shared.keys import Keyspace
from shared.messages import (
    Decision,
    Event,
    Heartbeat,
    ReleaseCmd,
    Sequencer,
    State,
    StopCmd,
    decode,
    decode_command,
    encode,
)
from shared.transport import wait_matching, wait_until
from tests.conftest import Procs, reliable_publisher, zenoh_flags


class Watch:
    def __init__(self, s: zenoh.Session, keys: Keyspace) -> None:
        self.cmds: list[Any] = []
        self.decisions: list[Decision] = []
        self.beats: list[float] = []
        self.states: list[State] = []
        self.events: list[Event] = []
        self.subs = [
            s.declare_subscriber(
                keys.cmd("pilot"), lambda x: self.cmds.append(decode_command(x.payload.to_bytes()))
            ),
            s.declare_subscriber(
                keys.decision(), lambda x: self.decisions.append(decode(x.payload.to_bytes(), Decision))
            ),
            s.declare_subscriber(
                keys.heartbeat(),
                self._on_beat,
            ),
            s.declare_subscriber(
                keys.state(), lambda x: self.states.append(decode(x.payload.to_bytes(), State))
            ),
            s.declare_subscriber(
                keys.event_any(), lambda x: self.events.append(decode(x.payload.to_bytes(), Event))
            ),
        ]

    def _on_beat(self, x: zenoh.Sample) -> None:
        decode(x.payload.to_bytes(), Heartbeat)  # each beat must be a valid Heartbeat
        self.beats.append(time.monotonic())

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _start(procs: Procs, endpoint: str, vehicle: str, *pilot_args: str) -> subprocess.Popen[bytes]:
    z = [*zenoh_flags(endpoint, listen=False), "--vehicle", vehicle]
    procs.start("-m", "sim", "--arena", "hallway", "--publish-depth", *z, name="sim")
    return procs.start("-m", "gcs", "fly", "--depth", "sim-truth", "--takeoff", *pilot_args, *z, name="pilot")


def _check_flight(w: Watch, pilot: subprocess.Popen[bytes], mode: str) -> None:
    motion = "go" if mode == "step" else "rc"
    ok = wait_until(lambda: sum(motion == c.KIND for c in w.cmds) >= 3 or pilot.poll() is not None, 90)
    assert ok and pilot.poll() is None, Procs.output(pilot)[-3000:]
    # Subscribed on cmd/pilot: the key is the source; the pilot sends no contradicting field, and
    # every command carries the run's session.
    assert all(c.source in (None, "pilot") for c in w.cmds) and len({c.session for c in w.cmds}) == 1
    flying = [s for s in w.states if s.flying and s.pose_m is not None]
    assert flying, "the vehicle never reported flying"
    start = flying[0].pose_m
    assert start is not None
    assert wait_until(
        lambda: (p := w.states[-1].pose_m) is not None and abs(p[0] - start[0]) + abs(p[1] - start[1]) > 0.3,
        30,
    ), "the vehicle did not move"
    d = w.decisions[-1]
    assert d.mode == mode and len(d.probs) == 49
    for k in ("decode", "depth", "view", "policy", "publish", "total"):
        assert d.latency_ms[k] >= 0
    assert d.latency_ms["total"] < 1000
    t0 = time.monotonic()
    assert wait_until(lambda: time.monotonic() - t0 > 1.0, 2)
    assert len([b for b in w.beats if b > t0]) >= 5


def test_step_mode_heuristic_flies_the_simulator(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace(vehicle="simstep")
    w = Watch(hub, keys)
    try:
        pilot = _start(procs, zenoh_endpoint, keys.vehicle)
        _check_flight(w, pilot, "step")
        # The simulator answered each move (the pilot waited for each before the next).
        assert any(e.code == "completed" and e.cmd_kind == "go" and e.cmd_source == "pilot" for e in w.events)
        assert not [e for e in w.events if e.code == "refused" and e.cause == "busy"]
    finally:
        w.close()


def test_rc_mode_policy_file_flies_the_simulator(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    keys = Keyspace(vehicle="simrc")
    policy = save_policy(tmp_path / "p.pt", DPPONet(), make_contract(motion="rc", rc_period_s=0.5))
    w = Watch(hub, keys)
    out = tmp_path / "out"
    try:
        pilot = _start(
            procs, zenoh_endpoint, keys.vehicle, "--mode", "rc", "--policy", str(policy), "--duration", "4",
            "--out", str(out),
        )  # fmt: skip
        _check_flight(w, pilot, "rc")
        assert w.decisions[-1].policy == "p.pt"
        rcs = [c for c in w.cmds if c.KIND == "rc"]
        assert all(c.ttl_ms == 750 for c in rcs if not c.is_zero())
        pilot.wait(60)
        assert pilot.returncode == 0, Procs.output(pilot)[-3000:]
        s = json.loads((out / "flight_summary.json").read_text())
        assert s["mode"] == "rc" and s["landed"] and s["decisions"] >= 3
        assert s["distance_m"] is not None and s["distance_m"] > 0.1
    finally:
        w.close()


def test_the_reflex_turns_in_place_when_every_move_is_blocked(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace(vehicle="simreflex")
    w = Watch(hub, keys)
    try:
        # A guard no hallway view can clear: every move is blocked, so the pilot turns in place.
        pilot = _start(
            procs, zenoh_endpoint, keys.vehicle, "--policy", "heuristic", "--reflex", "--reflex-guard-m",
            "500",
        )  # fmt: skip
        turns = lambda: [c for c in w.cmds if c.KIND == "move"]  # noqa: E731
        ok = wait_until(lambda: len(turns()) >= 3 or pilot.poll() is not None, 90)
        assert ok and pilot.poll() is None, Procs.output(pilot)[-3000:]
        # Each turn is a lone cw (or ccw) of the reflex's 20 degrees, on the same side: no step.
        assert {(c.op, c.deg) for c in turns()} in ({("cw", 20)}, {("ccw", 20)})
        assert not [c for c in w.cmds if c.KIND == "go"]
        # The pilot sends a move before it publishes the decision behind it: wait for that too.
        assert wait_until(lambda: len([x for x in w.decisions if x.reflex != "off"]) >= 3, 10)
        d = [x for x in w.decisions if x.reflex != "off"]
        assert all(x.reflex == "turn" and abs(x.turn_deg) == 20 for x in d[:3])
        assert all(x.policy_action is not None and x.clearance_m is not None for x in d[:3])
        # The vehicle turned where it was.
        flying = [s for s in w.states if s.flying and s.pose_m is not None]

        def turned() -> float:
            return abs(((w.states[-1].yaw_deg - flying[0].yaw_deg) + 180) % 360 - 180)

        assert wait_until(lambda: turned() > 30, 30)
        p0, p1 = flying[0].pose_m, w.states[-1].pose_m
        assert p0 is not None and p1 is not None and abs(p1[0] - p0[0]) + abs(p1[1] - p0[1]) < 0.3
    finally:
        w.close()


def test_the_reflex_refuses_relative_depth_at_start(procs: Procs) -> None:
    p = procs.start(
        "-m", "gcs", "fly", "--reflex", "--depth", "student", "--depth-model",
        "models/student/student.safetensors", "--no-multicast", name="pilot",
    )  # fmt: skip
    assert Procs.wait_exit(p, 60) == 2, Procs.output(p)
    assert "the reflex reads metres: --depth student gives 'inverse' depth" in Procs.output(p)


def test_mismatched_policy_is_refused_at_start(tmp_path: Path, procs: Procs) -> None:
    # Trained for rc, asked to fly step (the other direction is covered in test_policy.py).
    policy = save_policy(tmp_path / "p.pt", DPPONet(), make_contract(motion="rc", rc_period_s=0.5))
    p = procs.start(
        "-m", "gcs", "fly", "--policy", str(policy), "--mode", "step", "--no-multicast", name="pilot"
    )
    assert Procs.wait_exit(p, 60) == 2, Procs.output(p)
    out = Procs.output(p)
    assert "motion: policy 'rc', here 'step'" in out
    assert "rc.period_s: policy 0.5, here none" in out


def test_collision_in_the_simulator_holds_then_resumes(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    # A policy that always flies straight: it must meet the hallway's wall.
    net = DPPONet()
    with torch.no_grad():
        net.action_net.weight.zero_()
        net.action_net.bias.zero_()
        net.action_net.bias[24] = 10.0
    policy = save_policy(tmp_path / "straight.pt", net, make_contract())
    keys = Keyspace(vehicle="simhit")
    w = Watch(hub, keys)
    try:
        # Without the reflex, which would turn it away from the wall (the reflex's own test is above).
        pilot = _start(procs, zenoh_endpoint, keys.vehicle, "--policy", str(policy), "--no-reflex")

        def pilot_event(code: str, prefix: str) -> Event | None:
            return next(
                (e for e in w.events if e.origin == "pilot" and e.code == code and e.text.startswith(prefix)),
                None,
            )

        ok = wait_until(
            lambda: pilot_event("pilot_hold", "collision") is not None or pilot.poll() is not None, 120
        )
        assert ok and pilot.poll() is None, Procs.output(pilot)[-3000:]
        # The pilot holds on the state's collided flag; the simulator's event leaves from its own
        # thread, so it may land in this watch a little after the pilot's hold (seen under load).
        assert wait_until(lambda: any(e.code == "collision" and e.origin == "sim" for e in w.events), 10)
        n_stop = sum(c.KIND == "stop" for c in w.cmds)
        assert n_stop >= 1
        # The simulator's collided flag stays set; the pilot still resumes after its hold.
        n_go = sum(c.KIND == "go" for c in w.cmds)
        assert wait_until(lambda: pilot_event("pilot_resume", "resuming") is not None, 10), Procs.output(
            pilot
        )[-3000:]
        assert wait_until(lambda: sum(c.KIND == "go" for c in w.cmds) > n_go, 10)
    finally:
        w.close()


def test_operator_latch_taken_before_the_pilot_started(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace(vehicle="simop")
    w = Watch(hub, keys)
    z = [*zenoh_flags(zenoh_endpoint, listen=False), "--vehicle", keys.vehicle]
    pub = reliable_publisher(hub, keys.cmd("operator"))
    seq = Sequencer()
    try:
        procs.start("-m", "sim", "--arena", "hallway", "--publish-depth", "--airborne", *z, name="sim")
        assert wait_until(lambda: len(w.states) > 2, 60)
        assert wait_until(lambda: wait_matching(pub, 0.1), 10)
        pub.put(encode(seq.stamp(StopCmd())))
        assert wait_until(lambda: any(e.code == "operator_latched" for e in w.events), 10)
        # The pilot never saw that command: it learns of the latch from the vehicle's refusal.
        pilot = procs.start("-m", "gcs", "fly", "--depth", "sim-truth", *z, name="pilot")

        def pilot_event(code: str, prefix: str) -> bool:
            return any(e.origin == "pilot" and e.code == code and e.text.startswith(prefix) for e in w.events)

        ok = wait_until(lambda: pilot_event("pilot_hold", "operator") or pilot.poll() is not None, 90)
        assert ok and pilot.poll() is None, Procs.output(pilot)[-3000:]
        t = time.monotonic()
        n = len(w.cmds)
        assert wait_until(lambda: time.monotonic() - t > 1.5, 2)
        assert not [c for c in w.cmds[n:] if c.KIND in ("go", "move")]
        pub.put(encode(seq.stamp(ReleaseCmd())))
        assert wait_until(lambda: pilot_event("pilot_resume", "resuming"), 10), Procs.output(pilot)[-3000:]
        assert wait_until(lambda: any(e.code == "completed" and e.cmd_kind == "go" for e in w.events), 20)
    finally:
        pub.undeclare()
        w.close()
