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

import pytest
import zenoh

from gcs.policy.files import make_contract, save_policy
from gcs.policy.net import DPPONet
from shared.keys import Keyspace
from shared.messages import Decision, Event, Heartbeat, State, decode, decode_command
from shared.transport import wait_until
from tests.conftest import Procs, zenoh_flags


class Watch:
    def __init__(self, s: zenoh.Session, keys: Keyspace) -> None:
        self.cmds: list[Any] = []
        self.decisions: list[Decision] = []
        self.beats: list[float] = []
        self.states: list[State] = []
        self.events: list[Event] = []
        self.subs = [
            s.declare_subscriber(
                keys.cmd(), lambda x: self.cmds.append(decode_command(x.payload.to_bytes()))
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
                keys.event(), lambda x: self.events.append(decode(x.payload.to_bytes(), Event))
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
    assert all(c.source == "pilot" for c in w.cmds)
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
        # The simulator acknowledged moves (the pilot waited for each before the next).
        assert any(e.kind == "info" and e.reason.startswith("ok go") for e in w.events)
        assert not [e for e in w.events if e.kind == "rejected" and "busy" in e.reason]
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
            procs, zenoh_endpoint, keys.vehicle, "--mode", "rc", "--policy", str(policy), "--duration", "6",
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


@pytest.mark.parametrize("mode", ["step", "rc"])
def test_mismatched_policy_is_refused_at_start(tmp_path: Path, procs: Procs, mode: str) -> None:
    other = "rc" if mode == "step" else "step"
    contract = make_contract(motion=other, rc_period_s=0.5 if other == "rc" else None)  # type: ignore[arg-type]
    policy = save_policy(tmp_path / "p.pt", DPPONet(), contract)
    p = procs.start(
        "-m", "gcs", "fly", "--policy", str(policy), "--mode", mode, "--no-multicast", name="pilot"
    )
    assert p.wait(60) == 2
    out = Procs.output(p)
    assert f"motion: policy '{other}', here '{mode}'" in out
