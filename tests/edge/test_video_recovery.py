"""Video stops while state still arrives (the emulator withholds its stream): the edge rebuilds
its receiver, re-sends ``streamon``, says so, and has video back within 2 s of the stream's return;
state is never interrupted. Real UDP, the real emulator, real Zenoh sessions."""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import pytest
import zenoh

from shared.messages import now_ns
from shared.transport import wait_until
from tests.edge.conftest import Rig


class StateTimes:
    """Arrival times (this host's monotonic clock) of every state message on Zenoh."""

    def __init__(self, rig: Rig) -> None:
        self.times: list[float] = []
        self._lock = threading.Lock()
        self._sub = rig.pilot.session.declare_subscriber(rig.keys.state(), self._on)

    def _on(self, _s: zenoh.Sample) -> None:
        with self._lock:
            self.times.append(time.monotonic())

    def max_gap(self, since: float) -> float:
        with self._lock:
            t = [x for x in self.times if x >= since]
        return max((b - a for a, b in itertools.pairwise(t)), default=float("inf"))

    def close(self) -> None:
        self._sub.undeclare()


def _stall_and_recover(rig: Rig, for_s: float | None) -> tuple[float, float]:
    """Stall the emulator's video; returns (stream resumed -> first decoded frame, its restarts)."""
    edge, emu, p = rig.edge, rig.emu, rig.pilot
    assert edge.video_rx is not None
    assert wait_until(lambda: edge.frames_published > 10, 10.0), "no video before the stall"
    states = StateTimes(rig)
    try:
        t0, t0_ns = time.monotonic(), now_ns()
        emu.stall_video(for_s)
        p.wait_event("video_restart", timeout_s=5.0, since_ns=t0_ns)
        assert wait_until(lambda: emu.video_stalls[-1][1] is not None, 10.0), "the stall never ended"
        resumed = emu.video_stalls[-1][1]
        assert resumed is not None
        assert wait_until(
            lambda: edge.video_rx is not None and edge.video_rx.last_frame_monotonic > resumed, 5.0
        )
        back = edge.video_rx.last_frame_monotonic - resumed
        p.wait_event("video_back", timeout_s=3.0, since_ns=t0_ns)
        # State never stopped: 10 Hz all along (a gap of 0.5 s would be 5 datagrams lost).
        gap = states.max_gap(t0)
        assert gap < 0.5, f"state interrupted for {gap:.2f} s during the video stall"
        return back, edge.video_restarts
    finally:
        states.close()


@pytest.mark.timeout(60)
def test_a_video_stall_is_restarted_and_video_is_back_within_2s(rig_factory: Any) -> None:
    # 30 fps: a keyframe every second, as the Tello-like stream is configured.
    rig: Rig = rig_factory(emu_fps=30.0, edge={"video_stall_s": 1.0})
    back, restarts = _stall_and_recover(rig, 2.5)
    assert back <= 2.0, f"video back {back:.2f} s after the stream resumed"
    assert 1 <= restarts <= 3


@pytest.mark.timeout(60)
def test_a_stream_that_needs_streamon_again_is_asked_for_it(rig_factory: Any) -> None:
    # The stream stops until the client sends streamon: only the edge's restart brings it back.
    rig: Rig = rig_factory(emu_fps=30.0, edge={"video_stall_s": 1.0})
    back, restarts = _stall_and_recover(rig, None)
    assert back <= 2.0, f"video back {back:.2f} s after the stream resumed"
    assert restarts == 1
