"""Bad input to the real CLI (``python -m gcs ...`` as a subprocess): exit 2, one error line, no work.

Each case was a bug a new user hit: ``train --set bf16=maybe`` trained anyway, ``train --arena
halway`` printed a traceback per worker, ``eval --depth-model /nope`` flew the whole default
evaluation with the simulator's depth. The refusal comes before any work: nothing is written.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from shared.transport import wait_until
from tests.conftest import REPO, Procs, children
from tests.gcs.test_train_env import ENV_ID

#: A log line at error level (``shared.logs``: ``HH:MM:SS E name: message``).
ERROR_LINE = re.compile(r"^\d\d:\d\d:\d\d E ")

TOY = ["--env-id", ENV_ID, "--workers", "1", "--total-steps", "64", "--no-progress"]

CASES: dict[str, tuple[list[str], str]] = {
    "train-bool-maybe": (["train", *TOY, "--set", "bf16=maybe"], "expected a boolean"),
    "train-unknown-key": (["train", *TOY, "--set", "bff16=true"], "unknown training config key 'bff16'"),
    "train-int-as-float": (["train", *TOY, "--set", "n_steps=1.5"], "expected an integer, got 1.5"),
    "train-bad-arena": (
        ["train", "--workers", "1", "--total-steps", "64", "--no-progress", "--arena", "halway"],
        "unknown arena 'halway'; expected one of ('hallway', 'testbed', 'warehouse', 'meta')",
    ),
    "train-bad-env-kwarg": (
        ["train", *TOY, "--set", 'env_kwargs={"stepm": 0.5}'],
        "unexpected keyword argument 'stepm'",
    ),
    "eval-bad-arena": (
        ["eval", "--policy", "random", "--arena", "halway", "--runs", "1"],
        "unknown arena 'halway'",
    ),
    "eval-model-for-sim-truth": (
        ["eval", "--policy", "random", "--depth-model", "/nope", "--runs", "1"],
        "--depth-model /nope (no such file either): --depth sim-truth reads no model file",
    ),
    "eval-missing-student": (
        ["eval", "--policy", "random", "--depth", "student", "--depth-model", "/nope", "--runs", "1"],
        "/nope not found or incomplete; expected a student .safetensors file",
    ),
    "eval-negative-cap": (["eval", "--policy", "random", "--cap-m", "-5"], "--cap-m -5.0"),
    "eval-no-runs": (["eval", "--policy", "random", "--runs", "0"], "--runs 0: need at least one run"),
    "fly-rc-period-in-step-mode": (
        ["fly", "--policy", "heuristic", "--rc-period", "5"],
        "--rc-period 5.0: only --mode rc reads it (this flight is --mode step)",
    ),
    "fly-missing-student": (
        ["fly", "--policy", "heuristic", "--depth-model", "/nope"],
        "/nope not found or incomplete; expected a student .safetensors file",
    ),
    "fly-reflex-guard": (
        ["fly", "--reflex-guard-m", "0"],
        "--reflex-guard-m 0.0: the guard must be > 0 m",
    ),
    "fly-reflex-on-relative-depth": (
        ["fly", "--depth-model", "models/student/student.safetensors"],
        "the reflex reads metres: --depth student gives 'inverse' depth",
    ),
    "eval-reflex-guard": (
        ["eval", "--policy", "random", "--reflex", "--reflex-guard-m", "-1"],
        "--reflex-guard-m -1.0: the guard must be > 0 m",
    ),
    "depth-train-pilot-frames-relative": (
        ["depth-train", "--pilot-frames", "10"],
        "--pilot-frames needs --loss metric: the pilot's reflex reads metric depth",
    ),
    "depth-train-read-far-relative": (
        ["depth-train", "--read-far-weight", "2"],
        "--read-far-weight needs --loss metric: a relative student has no true scale to read far",
    ),
    "depth-train-read-far-negative": (
        ["depth-train", "--loss", "metric", "--read-far-weight", "-1"],
        "--read-far-weight must be >= 0, got -1",
    ),
    "depth-train-init-other-kind": (
        ["depth-train", "--loss", "metric", "--init", "models/student/student.safetensors"],
        "is a relative student; --loss metric trains the other kind",
    ),
    "depth-train-init-missing": (
        ["depth-train", "--loss", "metric", "--init", "/nope"],
        "--init: ",
    ),
    "eval-sitl-reflex-guard": (
        ["eval-sitl", "--reflex-guard-m", "0"],
        "--reflex-guard-m 0.0: the guard must be > 0 m",
    ),
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_refused_in_one_line_before_any_work(name: str, tmp_path: Path) -> None:
    argv, words = CASES[name]
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "gcs", *argv, "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=100,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr + r.stdout, r.stderr[-3000:]
    errors = [ln for ln in r.stderr.splitlines() if ERROR_LINE.match(ln)]
    assert len(errors) == 1 and words in errors[0], r.stderr
    # Nothing else a person would take for part of the refusal (an info line may come before it).
    others = [ln for ln in r.stderr.splitlines() if ln.strip() and not re.match(r"^\d\d:\d\d:\d\d I ", ln)]
    assert others == errors, r.stderr
    assert not out.exists()  # no run directory, no evaluation output


def test_ctrl_c_stops_a_command_in_one_line(procs: Procs, tmp_path: Path) -> None:
    # depth-train keeps nothing on Ctrl-C; it (and any command without its own handler) says so in
    # one line and exits 130, not with a KeyboardInterrupt traceback.
    p = procs.start(
        "-m", "gcs", "depth-train", "--out", str(tmp_path / "student"), "--frames", "5000", name="depth-train"
    )  # fmt: skip
    assert wait_until(lambda: "frames meta" in Procs.output(p), 120), Procs.output(p)[-2000:]
    p.send_signal(signal.SIGINT)
    assert Procs.wait_exit(p, 30) == 130, Procs.output(p)[-2000:]
    out = Procs.output(p)
    assert "interrupted: gcs depth-train stopped before it finished" in out and "Traceback" not in out, out[
        -2000:
    ]
    assert not (tmp_path / "student").exists()


def _alive(pid: int) -> bool:
    """Running (a zombie nobody has reaped yet counts as gone: PID 1 in a container may never)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _parallel_eval(procs: Procs, tmp_path: Path) -> tuple[subprocess.Popen[bytes], list[int]]:
    """``gcs eval --jobs 2`` started, once both of its pool's workers fly; (process, worker pids)."""
    p = procs.start(
        "-m", "gcs", "eval", "--jobs", "2", "--runs", "40", "--cap-m", "100", "--arena", "hallway",
        "--depth", "sim-truth", "--no-plots", "--out", str(tmp_path / "eval"), name="eval",
    )  # fmt: skip
    workers: list[int] = []

    def cmdline(pid: int) -> str:
        try:
            return Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
        except OSError:  # gone meanwhile
            return ""

    def pool_up() -> bool:
        workers[:] = [c for c in children(p.pid) if "spawn_main" in cmdline(c)]
        return len(workers) >= 2

    assert wait_until(pool_up, 120), Procs.output(p)[-2000:]
    return p, workers


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_ctrl_c_stops_a_parallel_eval_and_its_workers(procs: Procs, tmp_path: Path) -> None:
    # The cells run in a spawned process pool: a Ctrl-C used to leave its shutdown waiting forever.
    p, workers = _parallel_eval(procs, tmp_path)
    p.send_signal(signal.SIGINT)
    assert Procs.wait_exit(p, 30) == 130, Procs.output(p)[-2000:]
    out = Procs.output(p)
    assert "interrupted: gcs eval stopped before it finished" in out and "Traceback" not in out, out[-2000:]
    assert wait_until(lambda: not any(_alive(w) for w in workers), 10), workers


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_parallel_evals_workers_end_when_it_is_killed_outright(procs: Procs, tmp_path: Path) -> None:
    # SIGKILL runs no handler: the kernel's parent-death signal must end the cells, which used to
    # fly on until their cell (minutes of hallway runs) was done.
    p, workers = _parallel_eval(procs, tmp_path)
    p.kill()
    assert Procs.wait_exit(p, 10) == -signal.SIGKILL
    assert wait_until(lambda: not any(_alive(w) for w in workers), 10), [w for w in workers if _alive(w)]
