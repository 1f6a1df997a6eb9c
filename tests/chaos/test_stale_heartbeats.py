"""A pilot frozen (SIGSTOP) then thawed (SIGCONT) sends no late burst of old heartbeats: a real
``gcs fly`` process, a real subscriber counting what arrives and how old it is."""

from __future__ import annotations

import logging
import signal
import threading
import time

import zenoh

from shared.keys import Keyspace
from shared.messages import Heartbeat, decode
from shared.transport import wait_until
from tests.conftest import Procs, zenoh_flags

log = logging.getLogger(__name__)
KEYS = Keyspace(vehicle="staleburst")


def test_a_thawed_pilot_sends_current_heartbeats_not_a_burst_of_old_ones(
    procs: Procs, hub: zenoh.Session, zenoh_endpoint: str
) -> None:
    got: list[tuple[float, int]] = []  # (arrival, stamp) both wall-clock ns on this one host
    lock = threading.Lock()

    def on(s: zenoh.Sample) -> None:
        hb = decode(s.payload.to_bytes(), Heartbeat)
        with lock:
            got.append((time.time(), hb.stamp_ns))

    sub = hub.declare_subscriber(KEYS.heartbeat(), on)
    try:
        # No vehicle: the heartbeat runs while the pilot waits for one (60 s).
        pilot = procs.start(
            "-m", "gcs", "fly", "--depth", "sim-truth", "--vehicle-wait", "60", "--vehicle", KEYS.vehicle,
            *zenoh_flags(zenoh_endpoint, listen=False), name="pilot",
        )  # fmt: skip
        assert wait_until(lambda: len(got) >= 10, 60.0), Procs.output(pilot)[-3000:]
        pilot.send_signal(signal.SIGSTOP)
        time.sleep(2.0)
        t_cont = time.time()
        pilot.send_signal(signal.SIGCONT)
        assert wait_until(lambda: sum(1 for at, _ in list(got) if at > t_cont + 1.0) >= 3, 10.0), (
            "heartbeats did not resume"
        )
        with lock:
            after = [(at, stamp) for at, stamp in got if at >= t_cont]
        # Made before the freeze and delivered after it: at most what was already on its way.
        old = [stamp for at, stamp in after if stamp / 1e9 < t_cont - 0.5]
        first_s = [at for at, _ in after if at < t_cont + 0.3]
        log.info(
            "after SIGCONT: %d heartbeats made before the freeze, %d in the first 0.3 s",
            len(old),
            len(first_s),
        )
        assert len(old) <= 1, old
        assert len(first_s) <= 4, first_s  # 10 Hz: ~3 in 0.3 s, never a burst
        assert pilot.poll() is None
    finally:
        sub.undeclare()
