"""The edge dies in flight (kill -9) and a new ``python -m edge`` takes the flying drone over without
a take-off: it reports it flying, hovers it (the dead edge left sticks held) and flies the pilot's
commands. Real processes (the Tello emulator, two edges), a router, a test pilot's Zenoh session,
and the emulator's ground truth as the independent observer."""

from __future__ import annotations

import logging
import signal
import threading
import time

import pytest
import zenoh

from shared.keys import Keyspace
from shared.messages import MoveCmd, RcCmd, State, TakeoffCmd, Truth, decode, now_ns
from shared.tello_link import TelloPorts
from shared.transport import wait_until
from tests.conftest import Procs
from tests.edge.conftest import TestPilot

from .conftest import FrameCounter, Router

KEYS = Keyspace()
log = logging.getLogger(__name__)


class TruthWatch:
    """The emulator's true pose (sim/truth) with arrival times."""

    def __init__(self, session: zenoh.Session) -> None:
        self.samples: list[tuple[float, Truth]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(KEYS.truth_pose(), self._on)

    def _on(self, s: zenoh.Sample) -> None:
        t = decode(s.payload.to_bytes(), Truth)
        with self._lock:
            self.samples.append((time.monotonic(), t))

    def since(self, t0: float) -> list[Truth]:
        with self._lock:
            return [t for at, t in self.samples if at >= t0]

    def newest(self) -> Truth | None:
        with self._lock:
            return self.samples[-1][1] if self.samples else None

    def close(self) -> None:
        self._sub.undeclare()


class StateWatch:
    """The edge's state messages with arrival times."""

    def __init__(self, session: zenoh.Session) -> None:
        self.samples: list[tuple[float, State]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(KEYS.state(), self._on)

    def _on(self, s: zenoh.Sample) -> None:
        st = decode(s.payload.to_bytes(), State)
        with self._lock:
            self.samples.append((time.monotonic(), st))

    def first_flying_after(self, t0: float) -> float | None:
        with self._lock:
            return next((at for at, st in self.samples if at >= t0 and st.flying), None)

    def any_after(self, t0: float) -> bool:
        with self._lock:
            return any(at >= t0 for at, _ in self.samples)

    def close(self) -> None:
        self._sub.undeclare()


def _yaw_rate(truth: TruthWatch, window_s: float = 0.6) -> float:
    """deg/s of the true heading over the last ``window_s`` (unwrapped)."""
    t_end = time.monotonic()
    pts = [t for t in truth.since(t_end - window_s)]
    if len(pts) < 2:
        return float("nan")
    d = (pts[-1].yaw_deg - pts[0].yaw_deg + 180.0) % 360.0 - 180.0
    return abs(d) / window_s


@pytest.mark.timeout(150)
def test_a_restarted_edge_takes_over_the_flying_drone_without_a_takeoff(procs: Procs, router: Router) -> None:
    ports = TelloPorts.free()
    tello = ports.flags()
    procs.start(
        "-m", "sim", "--tello", "--tello-world", "open", "--tello-bind", "127.0.0.1", "--publish-truth",
        "--tello-render-size", "160x120", *tello, *router.flags(), name="emulator",
    )  # fmt: skip
    edge_args = ["-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", *tello, *router.flags()]
    pilot = TestPilot(router.session, KEYS)
    frames = FrameCounter(router.session, KEYS)
    truth = TruthWatch(router.session)
    states = StateWatch(router.session)
    try:
        edge1 = procs.start(*edge_args, name="edge1")
        pilot.alive()
        pilot.heartbeat()
        pilot.wait_event("link_up", "SDK mode", 40.0)
        assert wait_until(lambda: frames.count > 3, 20.0), "no video"
        up = pilot.send(TakeoffCmd())
        pilot.wait_answer(up, "completed", 20.0)
        took_off = time.monotonic()
        # The pilot turns on the sticks, and the edge dies with them held (the Tello holds them).
        pilot.send(RcCmd(yaw=60, ttl_ms=1000))
        assert wait_until(lambda: _yaw_rate(truth) > 20, 3.0), "not turning before the kill"
        edge1.send_signal(signal.SIGKILL)
        edge1.wait(5)
        killed = time.monotonic()
        time.sleep(1.0)
        assert _yaw_rate(truth) > 20, "the drone should still be turning on its held sticks"

        t_start, t_start_ns = time.monotonic(), now_ns()
        edge2 = procs.start(*edge_args, name="edge2")
        assert wait_until(lambda: states.first_flying_after(t_start) is not None, 20.0), Procs.output(edge2)
        flying_at = states.first_flying_after(t_start)
        assert flying_at is not None
        airborne = pilot.wait_event("airborne", "taken over", 5.0, since_ns=t_start_ns)
        # Hovered: the held sticks are cancelled.
        assert wait_until(lambda: _yaw_rate(truth) < 5, 3.0), "the new edge did not stop the held turn"
        # The pilot's commands fly at once, without a take-off; a takeoff is refused, never sent.
        again = pilot.send(TakeoffCmd())
        assert pilot.wait_answer(again, "refused", 5.0).cause == "already_flying"
        turn = pilot.send(MoveCmd(op="cw", deg=45))
        pilot.wait_answer(turn, "completed", 15.0)
        moved_at = time.monotonic()
        yaw0 = truth.newest().yaw_deg  # type: ignore[union-attr]
        for _ in range(8):
            pilot.send(RcCmd(yaw=-60, ttl_ms=400))
            time.sleep(0.1)
        assert wait_until(lambda: abs((truth.newest().yaw_deg - yaw0 + 180) % 360 - 180) > 15, 3.0)  # type: ignore[union-attr]
        # The drone never landed between the first take-off and now.
        assert all(t.flying for t in truth.since(took_off + 1.0)), "the drone landed during the hand-over"
        assert edge2.poll() is None
        log.info(
            f"takeover: kill -> new edge start {t_start - killed:.2f} s; new edge start -> state flying "
            f"{flying_at - t_start:.2f} s; -> airborne event {(airborne.stamp_ns - t_start_ns) / 1e9:.2f} s; "
            f"cw 45 completed {moved_at - t_start:.2f} s after start"
        )
    finally:
        states.close()
        truth.close()
        frames.close()
        pilot.close()
