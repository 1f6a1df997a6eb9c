"""Mean Safe Flight through the whole stack: ``sim --tello`` -> ``edge`` -> ``gcs fly``, real processes.

Each run starts three programs on loopback, as a user would fly the simulator through the edge:

- ``python -m sim --tello --publish-truth``: the simulator speaking the Tello's UDP protocol (SDK
  replies, 10 Hz state, real H.264 at 960x720), landed at fixed start pose ``i`` of the arena
  (``--seed`` = the layout seed, ``--start-index i``: the same poses as run ``i`` of ``gcs eval``);
  beside the protocol it publishes the vehicle's true pose and collision count on ``sim/truth``;
- ``python -m edge``: the relay, with its failsafes, decoding the H.264 and publishing JPEG frames;
- ``python -m gcs fly --takeoff``: the pilot, flying moves (not teleported steps) in real time on
  the depth backend it is given (the student by default), with its real latency.

Distance and collisions come only from ``sim/truth`` (never from the edge's estimate): the
horizontal path from take-off until the first collision, the cap or the run's time limit, the
paper's MSF definition (:class:`shared.msf.FlightAccount`). A run also ends if the vehicle lands
by itself (a failsafe) or a program exits; the record says why. The outputs are those of ``gcs
eval`` (``msf.json``, ``msf.md``, path maps), mode ``sitl-step``; the programs' logs go to
``logs/``.

Processes are joined by one Zenoh router session of this process (as ``zenohd`` would be): every
child connects to it with scouting off, and each run has its own vehicle id, so nothing from a
previous run can reach the next.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from gcs.evaluation.runner import RunRecord
from shared.keys import Keyspace
from shared.lifecycle import die_with_parent
from shared.messages import DropCounter, Truth, decode
from shared.msf import FlightAccount
from shared.tello_link import TelloPorts
from shared.transport import free_port, safe_callback

log = logging.getLogger(__name__)


@dataclass
class SitlSpec:
    """What to fly: arenas x runs, one policy, through the software-in-the-loop chain."""

    arenas: list[tuple[str, str]]
    policy: str
    runs: int = 5
    seed: int = 0
    cap_m: float = 50.0
    #: Seconds of flight after take-off before a run is cut (None: from the cap at 0.1 m/s + 60 s).
    time_limit_s: float | None = None
    depth: str = "student"
    #: Extra flags for ``gcs fly`` (e.g. ``["--depth-engine", "onnxruntime"]``).
    fly_args: list[str] = field(default_factory=list)
    #: Seconds to wait for take-off before a run counts as failed to start.
    takeoff_timeout_s: float = 90.0
    python: str = sys.executable

    def flight_limit_s(self) -> float:
        return self.time_limit_s if self.time_limit_s is not None else self.cap_m / 0.1 + 60.0


class _TruthWatch:
    """The newest ``sim/truth`` sample and a flight account fed by every one of them."""

    def __init__(self, session: Any, keys: Keyspace, cap_m: float) -> None:
        self.cond = threading.Condition()
        self.acc = FlightAccount(cap_m=cap_m)
        self.newest: Truth | None = None
        self.samples = 0
        self.flew = False
        self.collisions0: int | None = None
        self.collision_xy: tuple[float, float] | None = None
        self.decisions = 0
        self.drops = DropCounter("sitl truth", log)
        self._subs = [
            session.declare_subscriber(keys.truth_pose(), safe_callback(self._on_truth, self.drops)),
            session.declare_subscriber(keys.decision(), safe_callback(self._on_decision, self.drops)),
        ]

    def _on_truth(self, sample: Any) -> None:
        t = decode(sample.payload.to_bytes(), Truth)  # a MessageError is a counted drop (safe_callback)
        with self.cond:
            self.samples += 1
            self.newest = t
            if self.collisions0 is None:
                self.collisions0 = t.collisions
            if t.flying and not self.acc.done:
                self.flew = True
                x, y, z = t.pose_m
                self.acc.add(x, y, z)
                if t.collisions > self.collisions0:
                    self.acc.collide()
                    self.collision_xy = (x, y)
            self.cond.notify_all()

    def _on_decision(self, sample: Any) -> None:
        with self.cond:
            self.decisions += 1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class _Procs:
    """The run's child processes, each in its own session (signals reach only what we send)."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[IO[bytes]] = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        f = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop_all
        self._files.append(f)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}
        # Ended by the kernel if this process is killed outright (no emulator or edge left behind).
        p = subprocess.Popen(
            argv,
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )
        self.procs[name] = p
        return p

    def exited(self) -> list[str]:
        return [f"{n} (status {p.returncode})" for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, name: str, wait_s: float) -> None:
        p = self.procs.get(name)
        if p is None or p.poll() is not None:
            return
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s after SIGTERM: killing it", name, wait_s)
            p.kill()
            p.wait(5)

    def stop_all(self) -> None:
        # The pilot first (it lands the vehicle), then the edge, then the simulator under them.
        for name, wait_s in (("pilot", 20.0), ("edge", 10.0), ("emulator", 10.0)):
            self.stop(name, wait_s)
        for f in self._files:
            f.close()


def fly_one(
    spec: SitlSpec,
    session: Any,
    endpoint: str,
    arena: str,
    density: str,
    index: int,
    out: Path,
    vehicle: str,
) -> tuple[RunRecord, str]:
    """One run (module docstring); returns its record and why it ended."""
    keys = Keyspace(vehicle=vehicle)
    logs = out / "logs" / f"{arena}-{density}-{index}"
    logs.mkdir(parents=True, exist_ok=True)
    tello = TelloPorts.free().flags()
    zflags = ["--no-multicast", "--connect", endpoint, "--vehicle", vehicle]
    py = spec.python
    procs = _Procs(logs)
    watch = _TruthWatch(session, keys, spec.cap_m)
    t0 = time.monotonic()
    reason = ""
    t_air: float | None = None
    try:
        procs.start(
            "emulator",
            [py, "-m", "sim", "--tello", "--tello-bind", "127.0.0.1", *tello, "--publish-truth",
             "--arena", arena, "--density", density, "--seed", str(spec.seed), "--start-index", str(index),
             *zflags],
        )  # fmt: skip
        procs.start(
            "edge", [py, "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", *tello, *zflags]
        )
        procs.start(
            "pilot",
            [py, "-m", "gcs", "fly", "--takeoff", "--vehicle-wait", str(int(spec.takeoff_timeout_s)),
             "--policy", spec.policy, "--depth", spec.depth, "--out", str(logs), *spec.fly_args, *zflags],
        )  # fmt: skip
        limit = spec.flight_limit_s()
        while True:
            with watch.cond:
                watch.cond.wait(0.5)
                acc, newest, flew = watch.acc, watch.newest, watch.flew
            now = time.monotonic()
            if flew and t_air is None:
                t_air = now
            if acc.collided:
                reason = "collision"
                break
            if acc.capped:
                reason = "cap"
                break
            if t_air is not None and newest is not None and not newest.flying:
                reason = "landed by itself (a failsafe: see the logs)"
                break
            if t_air is not None and now - t_air > limit:
                reason = f"time limit ({limit:.0f} s)"
                break
            if t_air is None and now - t0 > spec.takeoff_timeout_s:
                reason = f"no take-off within {spec.takeoff_timeout_s:.0f} s"
                break
            dead = procs.exited()
            if dead:
                reason = "exited: " + ", ".join(dead)
                break
    finally:
        procs.stop_all()
        watch.close()
    acc = watch.acc
    record = RunRecord(
        arena=arena,
        density=density,
        policy=_label(spec.policy),
        depth=spec.depth,
        mode="sitl-step",
        run=index,
        seed=spec.seed,
        start_index=index,
        safe_flight_m=acc.safe_flight_m,
        collided=acc.collided,
        capped=acc.capped,
        steps=watch.decisions,
        max_reach_m=acc.max_reach_m,
        area_m2=acc.area_m2,
        env_safe_flight_m=acc.safe_flight_m,
        wall_s=time.monotonic() - t0,
        path=[(round(p[0], 3), round(p[1], 3)) for p in acc.path],
        collision_xy=watch.collision_xy,
    )
    return record, reason


def _label(policy: str) -> str:
    p = Path(policy)
    return p.stem if p.suffix else policy


def evaluate_sitl(
    spec: SitlSpec, out: Path, progress: Callable[[RunRecord, str], None] | None = None
) -> tuple[list[RunRecord], list[dict[str, Any]]]:
    """Every (arena, run) through the chain; returns the records and, per run, why it ended."""
    from shared.transport import ZenohOptions, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohOptions(mode="router", listen=[endpoint], multicast=False))
    records: list[RunRecord] = []
    ends: list[dict[str, Any]] = []
    n = 0
    try:
        for arena, density in spec.arenas:
            for i in range(spec.runs):
                n += 1
                rec, why = fly_one(spec, session, endpoint, arena, density, i, out, vehicle=f"sitl{n}")
                records.append(rec)
                ends.append({"arena": arena, "density": density, "run": i, "ended": why})
                if progress is not None:
                    progress(rec, why)
    finally:
        session.close()
    return records, ends
