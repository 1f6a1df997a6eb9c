"""The README's main job (``scripts/main_job.py``, ``make run``): sim + pilot, two real processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO


def _job(tmp_path: Path, *args: str, timeout: float = 150) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "scripts/main_job.py", "--out", str(tmp_path), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )


def test_main_job_flies_lands_and_summarises(tmp_path: Path) -> None:
    r = _job(tmp_path, "--duration", "4", "--seed", "3", "--start-index", "2")
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    # The start pose is the simulator's: the job passes it on.
    assert "--seed 3 --start-index 2" in out
    assert "flight summary" in out and "path plot" in out
    statuses = [
        line.split("status: ", 1)[1]
        for line in (tmp_path / "pilot.log").read_text().splitlines()
        if "status: " in line
    ]
    assert statuses, "the pilot showed no status line"
    # A person reads it in an 80-column terminal: every field fits.
    assert all(len(st) <= 80 and " hold " in st for st in statuses), statuses
    s = json.loads((tmp_path / "flight_summary.json").read_text())
    assert s["took_off"] and s["landed"] and s["decisions"] >= 1
    assert Path(s["plot"]).is_file()
    assert (tmp_path / "sim.log").stat().st_size > 0 and (tmp_path / "pilot.log").stat().st_size > 0


def test_main_job_fails_when_the_simulator_cannot_start(tmp_path: Path) -> None:
    r = _job(tmp_path, "--arena", "no-such-arena", timeout=90)
    assert r.returncode != 0
    assert "simulator" in (r.stdout + r.stderr)
