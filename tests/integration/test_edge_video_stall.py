"""``python -m edge`` and the emulator process (``--tello-video-stall``): the drone's stream stops
until ``streamon`` is sent again, while state goes on; the edge restarts its video, says so, and
frames reach a Zenoh subscriber again within 2 s (plus the 1 s it waits before deciding)."""

from __future__ import annotations

import itertools
import threading
import time

import pytest
import zenoh

from shared.keys import Keyspace
from shared.messages import now_ns
from shared.tello_link import TelloPorts
from shared.transport import wait_until
from tests.conftest import Procs
from tests.edge.conftest import TestPilot

from .conftest import FrameCounter, Router

KEYS = Keyspace()


@pytest.mark.timeout(120)
def test_a_stream_stopped_at_the_drone_comes_back(procs: Procs, router: Router) -> None:
    ports = TelloPorts.free()
    tello = ports.flags()
    # 4 s after the first streamon the stream stops until the next streamon.
    procs.start(
        "-m", "sim", "--tello", "--tello-world", "open", "--tello-bind", "127.0.0.1",
        "--tello-render-size", "160x120", "--tello-video-stall", "4:streamon", *tello, *router.flags(),
        name="emulator",
    )  # fmt: skip
    watch = TestPilot(router.session, KEYS)
    frames = FrameCounter(router.session, KEYS)
    frame_times: list[float] = []
    state_times: list[float] = []
    lock = threading.Lock()

    def on_frame(_s: zenoh.Sample) -> None:
        with lock:
            frame_times.append(time.monotonic())

    def on_state(_s: zenoh.Sample) -> None:
        with lock:
            state_times.append(time.monotonic())

    subs = [
        router.session.declare_subscriber(KEYS.camera(), on_frame),
        router.session.declare_subscriber(KEYS.state(), on_state),
    ]
    try:
        t0 = now_ns()
        edge = procs.start(
            "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", *tello, *router.flags(),
            name="edge",
        )  # fmt: skip
        restart = watch.wait_event("video_restart", "", 40.0, since_ns=t0)
        back = watch.wait_event("video_back", "", 10.0, since_ns=t0)
        assert restart.origin == "edge" and "streamon re-sent" in restart.text
        assert (back.stamp_ns - restart.stamp_ns) / 1e9 <= 2.0
        n = frames.count
        assert wait_until(lambda: frames.count > n + 5, 5.0), "frames did not keep coming"
        with lock:
            fts, sts = list(frame_times), list(state_times)
        # The stall: the longest gap between camera frames, and state all along it.
        gap_i = max(range(1, len(fts)), key=lambda i: fts[i] - fts[i - 1])
        a, b = fts[gap_i - 1], fts[gap_i]
        assert 1.0 <= b - a <= 3.5, f"video gap {b - a:.2f} s (1 s to decide, then <= 2 s to come back)"
        inside = [t for t in sts if a - 0.2 <= t <= b + 0.2]
        assert max((y - x for x, y in itertools.pairwise(inside)), default=9.9) < 0.5
        assert edge.poll() is None and frames.bad == 0
    finally:
        for s in subs:
            s.undeclare()
        frames.close()
        watch.close()
