"""Process lifecycle with real processes: a stop signal ends cleanly; a stalled teardown still ends."""

from __future__ import annotations

import os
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


INTERRUPTS = """
import time
from shared.lifecycle import interrupt_on_signals
interrupt_on_signals()
print("ready", flush=True)
try:
    time.sleep(60)
except KeyboardInterrupt as e:
    print("interrupted by", e, flush=True)
    raise SystemExit(0)
raise SystemExit(1)
"""

CALLS_BACK = """
import signal, time
from shared.lifecycle import on_stop_signals
seen = []
restore = on_stop_signals(seen.append)
print("ready", flush=True)
while len(seen) < 2:
    time.sleep(0.01)
print("seen", seen, flush=True)
restore()
assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
print("restored", flush=True)
time.sleep(60)
"""


def test_interrupt_on_signals_raises_keyboard_interrupt_named_after_the_signal(procs: Procs) -> None:
    p = procs.start("-c", INTERRUPTS, name="interrupts")
    assert wait_until(lambda: "ready" in Procs.output(p), 20.0), Procs.output(p)
    p.send_signal(signal.SIGTERM)
    assert Procs.wait_exit(p, 20) == 0, Procs.output(p)
    assert "interrupted by SIGTERM" in Procs.output(p)


def test_on_stop_signals_calls_back_each_time_and_restores(procs: Procs) -> None:
    p = procs.start("-c", CALLS_BACK, name="calls-back")
    assert wait_until(lambda: "ready" in Procs.output(p), 20.0), Procs.output(p)
    p.send_signal(signal.SIGINT)
    p.send_signal(signal.SIGTERM)  # pending signals run their handlers in signal-number order
    assert wait_until(lambda: "restored" in Procs.output(p), 20.0), Procs.output(p)
    assert "seen ['SIGINT', 'SIGTERM']" in Procs.output(p)
    p.send_signal(signal.SIGTERM)  # the default handler again: the process dies of it
    assert Procs.wait_exit(p, 20) == -signal.SIGTERM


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


STARTS_A_CHILD = """
import subprocess, sys, time
from shared.lifecycle import die_with_parent
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"],
                         start_new_session=True, preexec_fn=die_with_parent())
print("child", child.pid, flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead too (reaped by init soon): /proc says which.
    stat = Path(f"/proc/{pid}/stat")
    return not stat.is_file() or stat.read_text().split(") ")[-1][:1] != "Z"


def test_a_child_started_to_die_with_its_parent_ends_when_the_parent_is_killed(procs: Procs) -> None:
    # What `gcs demo` and `gcs eval-sitl` rely on: kill -9 of them leaves no simulator flying.
    p = procs.start("-c", STARTS_A_CHILD, name="parent")
    assert wait_until(lambda: "child " in Procs.output(p), 20.0), Procs.output(p)
    pid = int(Procs.output(p).split("child ", 1)[1].split()[0])
    assert _alive(pid)
    p.kill()
    p.wait(10)
    try:
        assert wait_until(lambda: not _alive(pid), 10.0), "the child outlived its killed parent"
    finally:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
