"""The edge's safety paths never wait on Zenoh, and poison on its keys is only ever a counted drop."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from shared.messages import RcCmd
from shared.transport import EventSender, wait_until
from sim.vehicle import wrap_deg

from .conftest import Rig


class HangingPublisher:
    """An event publisher whose put never returns until released (a put blocked by a frozen
    subscriber, for as long as the test needs)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()

    def put(self, payload: bytes) -> None:
        self.entered.set()
        self.release.wait(60)


class SticksLog:
    """Every ``rc`` the emulated drone received, with its arrival time (monotonic)."""

    def __init__(self, rig: Rig) -> None:
        self.rcs: list[tuple[float, str]] = []
        emu = rig.emu
        handle = emu._handle

        def recording(text: str, addr: tuple[str, int]) -> None:
            if text.startswith("rc "):
                self.rcs.append((time.monotonic(), text))
            handle(text, addr)

        emu._handle = recording  # type: ignore[method-assign]

    def first_after(self, t: float, text: str) -> float | None:
        return next((at for at, rc in list(self.rcs) if at >= t and rc == text), None)


def test_failsafe_hovers_and_lands_on_time_while_event_publishing_hangs(rig_factory: Any) -> None:
    rig: Rig = rig_factory(pilot_hover_s=0.5, pilot_land_s=1.5)
    hanging = HangingPublisher()
    real = rig.edge._events
    rig.edge._events = EventSender(hanging, "hanging events")
    try:
        p = rig.pilot
        p.alive()
        p.heartbeat()
        rig.fly()
        sticks = SticksLog(rig)
        p.send(RcCmd(fb=40, ttl_ms=1000))
        assert wait_until(lambda: float(np.linalg.norm(rig.vehicle.vel)) > 0.05, 3.0)
        assert hanging.entered.wait(5.0)  # take-off's event: the sender is now stuck for good
        # The pilot's last rc (the wire's longest ttl, 1 s) just before it dies: the rc dead-man
        # would hover at 1 s, so a hover before 0.9 s is the pilot-loss rule's (0.5 s).
        p.send(RcCmd(fb=40, ttl_ms=1000))
        t_cut = time.monotonic()
        p.heartbeat(False)
        p.alive(False)
        # The rule fires at 0.5 s and the drone hears rc 0 0 0 0 at once, events or not.
        assert wait_until(lambda: sticks.first_after(t_cut, "rc 0 0 0 0") is not None, 3.0), sticks.rcs[-5:]
        hover_at = sticks.first_after(t_cut, "rc 0 0 0 0")
        assert hover_at is not None
        assert hover_at - t_cut < 0.9, hover_at - t_cut
        # Land at 1.5 s, the events still stuck behind the hanging put.
        assert wait_until(lambda: not rig.vehicle.flying, 8.0)
        assert rig.edge._events.pending > 0
    finally:
        hanging.release.set()
        rig.edge._events.close(1.0)
        rig.edge._events = real


DEEP = b'{"kind": "land", "x": ' + b"[" * 1000 + b"]" * 1000 + b"}"


def test_poison_commands_and_heartbeats_are_dropped_and_counted(
    rig_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    rig: Rig = rig_factory()
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    poison = [
        DEEP,
        b'{"kind": "land", "seq": 18446744073709551616}',
        bytes(5_000_000),
        np.random.default_rng(0).bytes(700),
    ]
    for payload in poison:
        p.put_raw(payload)
        p.put_raw_heartbeat(payload)
    drops = rig.edge.drops
    assert wait_until(lambda: drops.total >= 2 * len(poison), 10.0), dict(drops.counts)
    assert {"too_deep", "out_of_range", "too_large", "malformed"} <= set(drops.counts), dict(drops.counts)
    # The deep one (2 KB) is over the heartbeat's 1 KB limit: refused before it is even read.
    assert {"heartbeat_too_large", "heartbeat_out_of_range", "heartbeat_malformed"} <= set(drops.counts)
    assert rig.vehicle.flying  # none of it was taken for a land
    # Still commanded: a valid rc after the flood moves the drone.
    yaw0 = rig.vehicle.yaw_deg
    p.send(RcCmd(yaw=60, ttl_ms=1000))
    assert wait_until(lambda: abs(wrap_deg(rig.vehicle.yaw_deg - yaw0)) > 5, 5.0)
    assert "Traceback" not in caplog.text
