"""Process lifecycle: one way for every long-running program to stop cleanly on SIGINT/SIGTERM."""

from __future__ import annotations

import logging
import signal
import threading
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
