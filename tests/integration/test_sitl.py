"""Software in the loop, all real processes on loopback: ``python -m sim --tello`` (the simulator
speaking the Tello's UDP protocol) + ``python -m edge`` + ``python -m gcs fly``.

The pilot is the real ``gcs fly`` (``--depth sim-truth``: the emulator publishes ground-truth
depth beside the protocol, so the test does not depend on the student's speed); it is killed with
SIGKILL, then a second one is frozen with SIGSTOP: the edge must hover within about 1 s and land
within 6 s both times.
"""

from __future__ import annotations

import signal
import subprocess
import time
from typing import Any

from shared.keys import Keyspace
from shared.messages import now_ns
from shared.tello_link import TelloPorts
from shared.transport import wait_until
from tests.conftest import Procs
from tests.edge.conftest import TestPilot

from .conftest import FrameCounter, Router

KEYS = Keyspace()


def start_sitl(procs: Procs, router: Router, extra_edge: list[str] | None = None) -> dict[str, Any]:
    ports = TelloPorts.free()
    tello = ports.flags()
    emu_args = [
        "-m",
        "sim",
        "--tello",
        "--tello-bind",
        "127.0.0.1",
        "--publish-depth",
        *tello,
        *router.flags(),
    ]
    emu = procs.start(*emu_args, name="emulator")
    edge = procs.start(
        "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", *tello, *router.flags(),
        *(extra_edge or []), name="edge",
    )  # fmt: skip
    return {"ports": ports, "emu": emu, "edge": edge, "emu_args": emu_args}


def start_pilot(procs: Procs, router: Router) -> subprocess.Popen[bytes]:
    return procs.start(
        "-m", "gcs", "fly", "--takeoff", "--depth", "sim-truth", "--vehicle-wait", "60", *router.flags(),
        name="pilot",
    )  # fmt: skip


def _vel(watch: TestPilot) -> float:
    st = watch.newest_state()
    return 1e9 if st is None else max(abs(v) for v in st.vel_cm_s)


def _flying(watch: TestPilot) -> bool:
    st = watch.newest_state()
    return st is not None and st.flying


def _progress(watch: TestPilot) -> float:
    st = watch.newest_state()
    return 0.0 if st is None or st.extra is None else st.extra.get("est_moves_m", 0.0)


def _fly_until_moving(watch: TestPilot, procs: Procs, router: Router) -> subprocess.Popen[bytes]:
    t0 = now_ns()
    pilot = start_pilot(procs, router)
    watch.wait_event("took_off", "", 60.0, since_ns=t0)
    start = _progress(watch)
    assert wait_until(lambda: _progress(watch) >= start + 0.3, 30.0), Procs.output(pilot)[-2000:]
    return pilot


def _check_failsafe(watch: TestPilot, t_cut: float, cut_ns: int, why: str) -> None:
    hover = watch.wait_event("hover", why, 5.0, since_ns=cut_ns, cause="pilot_lost")
    hover_s = (hover.stamp_ns - cut_ns) / 1e9
    assert hover_s <= 1.4, f"hover came {hover_s:.2f} s after the pilot was cut"
    assert wait_until(lambda: _vel(watch) < 15, 2.0), "the vehicle did not stop"
    land = watch.wait_event("land", "-> land", 8.0, since_ns=cut_ns, cause="pilot_lost")
    land_s = (land.stamp_ns - cut_ns) / 1e9
    assert 4.5 <= land_s <= 6.0, f"land commanded {land_s:.2f} s after the pilot was cut"
    assert wait_until(lambda: not _flying(watch), 8.0), "did not land"


def test_sitl_fly_then_kill9_and_sigstop_of_the_pilot(procs: Procs, router: Router) -> None:
    watch = TestPilot(router.session, KEYS)  # observes only: no pilot token, no heartbeat
    frames = FrameCounter(router.session, KEYS)
    try:
        rig = start_sitl(procs, router)
        assert wait_until(lambda: _vel(watch) < 1e9, 30.0), Procs.output(rig["edge"])[-2000:]
        # 1. The real pilot flies the simulator through the edge: frames and commands flow.
        pilot = _fly_until_moving(watch, procs, router)
        assert frames.count > 10 and frames.sizes == {(960, 720)} and frames.bad == 0
        # 2. kill -9: its liveliness token goes at once; hover at 1 s, land at 5 s.
        cut_ns, t_cut = now_ns(), time.monotonic()
        pilot.send_signal(signal.SIGKILL)
        _check_failsafe(watch, t_cut, cut_ns, "-> hover")
        # 3. kill -STOP: alive (its token stays until the lease) but hung: the heartbeat says so.
        pilot = _fly_until_moving(watch, procs, router)
        cut_ns, t_cut = now_ns(), time.monotonic()
        pilot.send_signal(signal.SIGSTOP)
        _check_failsafe(watch, t_cut, cut_ns, "no pilot heartbeat")
        assert rig["edge"].poll() is None and rig["emu"].poll() is None
    finally:
        frames.close()
        watch.close()
