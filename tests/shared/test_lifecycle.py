"""Process lifecycle with real processes: a stop signal ends cleanly; a stalled teardown still ends."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from shared.transport import wait_until
from tests.conftest import Procs

STALLS = """
import logging, time
from shared.lifecycle import exit_watchdog
logging.basicConfig(level=logging.INFO)
exit_watchdog(0.5, 3, "the work is done")
time.sleep(60)  # a teardown that never returns
"""

FINISHES = """
from shared.lifecycle import exit_watchdog
exit_watchdog(30.0, 3, "the work is done")
"""

WAITS = """
import logging
from shared.lifecycle import stop_on_signals
logging.basicConfig(level=logging.INFO)
stop = stop_on_signals("closing")
print("ready", flush=True)
stop.wait(60)
raise SystemExit(0 if stop.signal_name == "SIGTERM" else 1)
"""


def test_stalled_teardown_exits_with_its_code_and_the_stacks(procs: Procs) -> None:
    t0 = time.monotonic()
    p = procs.start("-c", STALLS, name="stalls")
    assert Procs.wait_exit(p, 20) == 3, Procs.output(p)
    assert time.monotonic() - t0 < 15
    out = Procs.output(p)
    assert "teardown still running after 0.5 s (the work is done): exiting with 3" in out
    # The stalled main thread's stack: the script's line 6, the sleep that never returns.
    assert 'File "<string>", line 6 in <module>' in out.split("stacks follow")[1]


def test_watchdog_does_not_hold_a_finished_process(procs: Procs) -> None:
    t0 = time.monotonic()
    p = procs.start("-c", FINISHES, name="finishes")
    assert Procs.wait_exit(p, 20) == 0, Procs.output(p)
    assert time.monotonic() - t0 < 15  # not the watchdog's 30 s


def test_sigterm_sets_the_stop_signal(procs: Procs, tmp_path: Path) -> None:
    p = procs.start("-c", WAITS, name="waits")
    assert wait_until(lambda: "ready" in Procs.output(p), 20.0), Procs.output(p)
    p.send_signal(signal.SIGTERM)
    assert Procs.wait_exit(p, 20) == 0, Procs.output(p)
    assert "SIGTERM: closing" in Procs.output(p)
