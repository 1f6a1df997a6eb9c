"""Process lifecycle: one way for every long-running program to stop cleanly on SIGINT/SIGTERM."""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import sys
import threading
import time
from types import FrameType

log = logging.getLogger(__name__)


class StopSignal(threading.Event):
    """An event set by SIGINT or SIGTERM; ``signal_name`` says which (None until then)."""

    signal_name: str | None = None


def stop_on_signals(what: str = "stopping") -> StopSignal:
    """Install SIGINT and SIGTERM handlers that set (and return) a :class:`StopSignal`.

    Call it from the main thread before declaring anything on Zenoh, so a signal during start-up
    still ends in a clean exit (sessions closed, liveliness tokens dropped, files finished).
    """
    stop = StopSignal()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.signal_name = signal.Signals(signum).name
        log.info("%s: %s", stop.signal_name, what)
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    return stop


def exit_watchdog(after_s: float, code: int, done: str) -> threading.Thread:
    """Exit the process with ``code`` if it is still running ``after_s`` seconds from now.

    For a process whose work is finished (``done`` says what is safe, e.g. "the recording is
    complete") and whose remaining teardown (undeclaring, closing Zenoh) waits on the network or
    on other threads. If that teardown stalls, the process still ends, it logs why, and it writes
    every thread's stack to stderr, so the stall can be found. It never cuts work short: start it
    only after the work is done.
    """

    def _fire() -> None:
        time.sleep(after_s)
        log.error(
            "teardown still running after %.1f s (%s): exiting with %d; stacks follow", after_s, done, code
        )
        for h in logging.getLogger().handlers:
            h.flush()
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(code)

    t = threading.Thread(target=_fire, name="exit-watchdog", daemon=True)
    t.start()
    return t
