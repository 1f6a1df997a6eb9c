"""The main job, ``python -m gcs demo`` (``make run``): the simulator and the pilot as two real child
programs, the flight shown from their typed messages, Ctrl-C at any moment ending everything."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gcs.commands.demo import Ending
from tests.conftest import REPO, children

#: A progress line, as a person reads it (the demo prints them to stdout; here not a terminal).
PROGRESS = re.compile(r"^t=\s*\d+s ")


class Demo:
    """``python -m gcs demo`` in its own session, as a shell runs it: a signal sent to its process
    group is a terminal's Ctrl-C (the demo's children have sessions of their own)."""

    def __init__(self, tmp: Path, *args: str) -> None:
        self.out = tmp / "out"
        self.log = tmp / "demo.log"
        with self.log.open("wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "gcs", "demo", "--out", str(self.out), *args],
                cwd=REPO,
                stdout=f,
                stderr=subprocess.STDOUT,
                env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"},
                start_new_session=True,
            )

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, pattern: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if re.search(pattern, self.text(), re.MULTILINE):
                return
            if self.proc.poll() is not None:
                pytest.fail(f"the demo exited ({self.proc.returncode}) before {pattern!r}:\n{self.text()}")
            time.sleep(0.1)
        pytest.fail(f"no {pattern!r} after {timeout_s:g} s:\n{self.text()}")

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the demo still running after {timeout_s:g} s:\n{self.text()}")

    def kill(self) -> None:
        for pid in [*children(self.proc.pid), self.proc.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait(5)


def running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.fixture
def demos(tmp_path: Path) -> Iterator[list[Demo]]:
    started: list[Demo] = []
    try:
        yield started
    finally:
        for d in started:
            if d.proc.poll() is None:
                d.kill()


@pytest.mark.timeout(240)
def test_demo_flies_lands_and_summarises(tmp_path: Path, demos: list[Demo]) -> None:
    demo = Demo(tmp_path, "--duration", "4", "--seed", "3", "--start-index", "2")
    demos.append(demo)
    rc = demo.wait(200)
    out = demo.text()
    assert rc == 0, out[-4000:]
    # The start pose is the simulator's: the demo passes it on.
    assert "--seed 3 --start-index 2" in out
    assert "flight summary" in out and "path plot" in out
    progress = [ln for ln in out.splitlines() if PROGRESS.match(ln)]
    # A person reads it in an 80-column terminal: every field fits.
    assert progress and all(len(ln) <= 80 for ln in progress), progress
    assert any(" flying dec " in ln and " hold " in ln for ln in progress), progress
    s = json.loads((demo.out / "flight_summary.json").read_text())
    assert s["took_off"] and s["landed"] and s["decisions"] >= 1
    assert Path(s["plot"]).is_file()
    # What the demo saw, it saw on the keys as typed messages: the pilot's decisions and events,
    # the vehicle's state, none dropped as undecodable.
    seen = json.loads((demo.out / "demo.json").read_text())
    assert 1 <= seen["decisions"] <= s["decisions"], (seen, s["decisions"])
    assert seen["took_off"] and seen["landed_at_end"] and seen["states"] > 0
    assert seen["events"]["pilot_start"] == 1 and seen["events"]["pilot_exit"] == 1
    assert seen["events"]["took_off"] == 1 and seen["events"]["landed"] == 1
    assert seen["dropped"] == {} and not seen["interrupted"]
    assert (demo.out / "sim.log").stat().st_size > 0 and (demo.out / "pilot.log").stat().st_size > 0


@pytest.mark.timeout(240)
def test_ctrl_c_in_flight_lands_writes_the_summary_and_leaves_no_child(
    tmp_path: Path, demos: list[Demo]
) -> None:
    demo = Demo(tmp_path, "--duration", "120")
    demos.append(demo)
    demo.wait_for(r"^t=\s*\d+s flying dec [1-9]", 150)
    kids = children(demo.proc.pid)
    assert len(kids) == 2, kids  # the simulator and the pilot
    t0 = time.monotonic()
    os.killpg(demo.proc.pid, signal.SIGINT)
    rc = demo.wait(60)
    took = time.monotonic() - t0
    out = demo.text()
    assert rc == 130, out[-4000:]
    assert not [k for k in kids if running(k)], out[-2000:]
    s = json.loads((demo.out / "flight_summary.json").read_text())
    assert s["took_off"] and s["landed"] and s["exit_reason"] == "signal", s
    assert json.loads((demo.out / "demo.json").read_text())["interrupted"]
    assert "flight summary" in out
    # The landing in the simulator is a few seconds; the pilot's summary and plot a few more
    # (10 s in all at a load of 5 on 2 cores).
    assert took < 30, f"{took:.1f} s from Ctrl-C to exit:\n{out[-2000:]}"


@pytest.mark.timeout(240)
def test_a_simulator_lost_in_flight_ends_the_pilot_and_fails(tmp_path: Path, demos: list[Demo]) -> None:
    demo = Demo(tmp_path, "--duration", "120")
    demos.append(demo)
    demo.wait_for(r"^t=\s*\d+s flying dec [1-9]", 150)
    kids = children(demo.proc.pid)
    sim = next(k for k in kids if " -m sim " in Path(f"/proc/{k}/cmdline").read_text().replace("\0", " "))
    os.kill(sim, signal.SIGKILL)
    rc = demo.wait(60)
    out = demo.text()
    assert rc == 1, out[-4000:]
    assert "the simulator exited during the flight" in out, out[-2000:]
    assert not [k for k in kids if running(k)], out[-2000:]


@pytest.mark.timeout(120)
def test_ctrl_c_while_starting_leaves_no_child(tmp_path: Path, demos: list[Demo]) -> None:
    demo = Demo(tmp_path)
    demos.append(demo)
    demo.wait_for(r"^t=\s*\d+s (starting the simulator|simulator up)", 60)
    kids = children(demo.proc.pid)
    assert kids, "no child process started"
    t0 = time.monotonic()
    os.killpg(demo.proc.pid, signal.SIGINT)
    rc = demo.wait(30)
    assert rc == 130, demo.text()[-4000:]
    assert not [k for k in kids if running(k)], demo.text()[-2000:]
    assert time.monotonic() - t0 < 20, demo.text()[-2000:]


@pytest.mark.timeout(120)
def test_a_simulator_that_refuses_its_arguments_is_one_line_and_status_2(
    tmp_path: Path, demos: list[Demo]
) -> None:
    demo = Demo(tmp_path, "--arena", "no-such-arena")
    demos.append(demo)
    rc = demo.wait(90)
    out = demo.text()
    assert rc == 2, out
    errors = [ln for ln in out.splitlines() if " E " in ln]
    assert len(errors) == 1 and "simulator" in errors[0] and "no-such-arena" in errors[0], out
    assert "Traceback" not in out


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--duration", "0"], "--duration"),
        (["--start-index", "-1"], "--start-index"),
        (["--policy", "/no/such/policy.pt"], "--policy"),
    ],
)
def test_bad_input_is_one_line_and_status_2_before_anything_starts(
    tmp_path: Path, args: list[str], says: str
) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "demo", "--out", str(tmp_path / "out"), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    errors = [ln for ln in r.stderr.splitlines() if " E " in ln]
    assert len(errors) == 1 and says in errors[0], r.stderr
    assert not (tmp_path / "out").exists()  # nothing started, nothing written


class _FakePilot:
    """What ``Ending`` needs of a child: ``signal``, recorded."""

    def __init__(self) -> None:
        self.sent: list[int] = []

    def signal(self, sig: int = signal.SIGTERM) -> None:
        self.sent.append(sig)


@pytest.fixture
def short_waits(monkeypatch: pytest.MonkeyPatch) -> None:
    from gcs.commands import demo

    monkeypatch.setattr(demo, "LAND_WAIT_S", 0.2)
    monkeypatch.setattr(demo, "FINISH_WAIT_S", 0.6)
    monkeypatch.setattr(demo, "KILL_AFTER_S", 0.2)


def _tick_for(ending: Ending, seconds: float, landed: bool) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        ending.tick(landed)
        time.sleep(0.01)


def test_each_ctrl_c_goes_one_step_further(short_waits: None) -> None:
    pilot = _FakePilot()
    ending = Ending(pilot)
    ending.tell()
    assert pilot.sent == [signal.SIGTERM]  # land and write the summary
    ending.tell()
    assert pilot.sent == [signal.SIGTERM] * 2  # do not wait for the landing
    ending.tell()
    assert pilot.sent == [signal.SIGTERM] * 2 + [signal.SIGKILL]


def test_a_pilot_still_flying_is_told_again_then_killed(short_waits: None) -> None:
    pilot = _FakePilot()
    ending = Ending(pilot)
    ending.tell()
    _tick_for(ending, 0.1, landed=False)
    assert pilot.sent == [signal.SIGTERM]
    _tick_for(ending, 0.5, landed=False)
    assert pilot.sent == [signal.SIGTERM, signal.SIGTERM, signal.SIGKILL]


def test_a_landed_pilot_gets_the_time_to_write_its_summary(short_waits: None) -> None:
    pilot = _FakePilot()
    ending = Ending(pilot)
    ending.tell()
    _tick_for(ending, 0.4, landed=True)  # past LAND_WAIT_S, within FINISH_WAIT_S of the landing
    assert pilot.sent == [signal.SIGTERM]
    _tick_for(ending, 0.4, landed=True)
    assert pilot.sent[:2] == [signal.SIGTERM, signal.SIGTERM]


def test_the_closing_progress_line_is_not_the_last_one_again() -> None:
    import io

    from gcs.commands.demo import Display

    out = io.StringIO()
    d = Display(out)
    d.progress("t=  69s landed dec 41 dist 15.1m", "landed")
    d.progress("t=  74s landed dec 41 dist 15.1m", "end")  # nothing new since: not printed
    assert out.getvalue().splitlines() == ["t=  69s landed dec 41 dist 15.1m"]
    out2 = io.StringIO()
    d2 = Display(out2)
    d2.progress("t=  69s landing dec 41 dist 15.1m", "landing")
    d2.progress("t=  74s landed dec 42 dist 15.3m", "end")  # something new: printed
    assert out2.getvalue().splitlines()[-1] == "t=  74s landed dec 42 dist 15.3m"


def test_demo_help_states_each_config_fields_default() -> None:
    from gcs.commands.demo import DemoConfig, add_arguments
    from tests.gcs.help_defaults import assert_help_states_defaults, help_lines

    assert assert_help_states_defaults(add_arguments, DemoConfig) == 9
    lines = help_lines(add_arguments)
    assert "(default: the shipped D-PPO policy, models/policy/dppo.pt)" in lines["--policy"]
    assert "(default: 60.0)" in lines["--duration"] and "(default: student)" in lines["--depth"]
