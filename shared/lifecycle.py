"""Process lifecycle: one way for every long-running program to stop cleanly on SIGINT/SIGTERM.

The programs install their signal handlers here only (never ``signal.signal`` themselves):

- :func:`stop_on_signals`: an event to poll (nodes, workers, recorders);
- :func:`on_stop_signals`: a callback with the signal's name, e.g. the pilot's "land, and on a
  second signal stop waiting for the landing"; returns a function restoring the old handlers;
- :func:`interrupt_on_signals`: ``KeyboardInterrupt`` in the main thread, for a loop that polls
  no flag (SB3's ``learn()``: the trainer saves its checkpoint on the way out);
- :func:`exit_on_signals`: ``SystemExit``, so start-up unwinds through its context managers.

SIGINT is always set explicitly: a job started with ``&`` from a script inherits it ignored.
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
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

    def _on_signal(name: str) -> None:
        stop.signal_name = name
        log.info("%s: %s", name, what)
        stop.set()

    on_stop_signals(_on_signal)
    return stop


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def on_stop_signals(handler: Callable[[str], None]) -> Callable[[], None]:
    """Call ``handler(name)`` (``"SIGINT"``, ``"SIGTERM"``) on each stop signal, in the main thread.

    Returns a function that puts the previous handlers back. The handler runs between two
    bytecodes of the main thread: it should set flags, not take locks the main thread may hold.
    """

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        handler(signal.Signals(signum).name)

    old = {s: signal.signal(s, _on_signal) for s in STOP_SIGNALS}

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)

    return restore


def interrupt_on_signals() -> Callable[[], None]:
    """SIGINT and SIGTERM (docker stop, a job scheduler) raise ``KeyboardInterrupt(name)``.

    For work that polls no stop flag: the interrupt unwinds it as Ctrl-C does, through the code
    that saves on the way out. Returns the restoring function of :func:`on_stop_signals`.
    """

    def _raise(name: str) -> None:
        raise KeyboardInterrupt(name)

    return on_stop_signals(_raise)


def exit_on_signals(code: int = 0) -> Callable[[], None]:
    """SIGINT and SIGTERM raise ``SystemExit(code)``: start-up unwinds through its context managers.

    For the moments before a program installs its own handlers (after opening its session).
    """

    def _exit(_name: str) -> None:
        raise SystemExit(code)

    return on_stop_signals(_exit)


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


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` for ``subprocess.Popen`` that ends the child (SIGTERM) when this process
    dies, however it dies (kill -9 included); None off Linux, where it is not available.

    A program that starts others in their own session (so a terminal's Ctrl-C reaches only it,
    and it can land the vehicle first) leaves them running if it is killed outright: a simulator
    and a pilot flying on with nobody watching. SIGTERM is what each child takes as "land and
    stop". The kernel sends it when the *thread* that started the child ends: start children from
    the main thread. The function is made here, before the fork, so the child only calls libc.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def preexec() -> None:
        _arm_parent_death(prctl, parent)

    return preexec


def end_with_parent(parent: int) -> None:
    """Called in a worker process (a process pool's initializer, with the pool owner's pid):
    SIGTERM it when ``parent`` dies, however it dies; nothing off Linux.

    A pool's workers otherwise outlive an owner killed with SIGKILL until their current task ends
    (an evaluation cell flies for minutes, burning the cores the next run needs). The same
    kernel rule as :func:`die_with_parent`: the thread that started the worker must be the one
    that lives as long as the owner (a pool created from the main thread).
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    _arm_parent_death(ctypes.CDLL(None, use_errno=True).prctl, parent)


def _arm_parent_death(prctl: Callable[..., int], parent: int) -> None:
    prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before prctl: nobody will send it
        os.kill(os.getpid(), signal.SIGTERM)
