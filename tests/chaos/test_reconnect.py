"""A session reconnects to a router <= 1.5 s after the router, down 3 s, is back (Zenoh's default
retry took 2.8-3.3 s here: shared.transport.CONTROL_LINK_RETRY)."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import pytest

from bench.chaos import Procs, RouterProc
from shared.transport import ZenohOptions, open_session, wait_until

log = logging.getLogger(__name__)


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_a_session_reconnects_fast_after_a_3s_router_outage(tmp_path: Path, mode: str) -> None:
    procs = Procs(tmp_path)
    router = RouterProc(procs)
    try:
        router.start()
        s = open_session(ZenohOptions(mode=mode, connect=[router.endpoint], multicast=False))
        try:
            connected = lambda: len(list(s.info.routers_zid())) > 0  # noqa: E731
            assert wait_until(connected, 10.0)
            router.kill()
            assert wait_until(lambda: not connected(), 5.0), "the session never saw the router go"
            time.sleep(3.0)
            seen: list[float] = []

            def watch() -> None:  # the moment it reconnects, while start() still waits for the router
                if wait_until(connected, 15.0, poll_s=0.005):
                    seen.append(time.time())

            t = threading.Thread(target=watch, daemon=True)
            t.start()
            router.start()
            t.join(15.0)
            assert seen, "no reconnection within 15 s"
            # From the moment the router's port accepted a connection (wall clocks of one host).
            took = max(0.0, seen[0] - router.up_wall)
            log.info("%s session reconnected %.3f s after the router came back", mode, took)
            assert took <= 1.5, took
        finally:
            s.close()
    finally:
        procs.stop_all()
