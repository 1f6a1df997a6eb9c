"""The main job (``make run``): fly the simulator closed-loop, two processes on one machine.

Starts ``python -m sim --arena hallway`` and ``python -m gcs fly --takeoff --duration 60``,
connected by an explicit loopback endpoint on a free port (no router, no multicast needed, so it
also works where multicast is off), shows the pilot's live status line, and ends with the flight
summary and the path plot. Exit status 0 only when both processes ran, the vehicle took off,
flew and landed, and the summary was written.

No flags are needed; ``--duration``, ``--arena``, ``--seed``, ``--start-index`` (the simulator's
layout seed and fixed start pose: the default 0/0 is run 0 of the held-out evaluation),
``--policy``, ``--depth``, ``--mode`` and ``--out`` are there for the curious. Depth is the
embedded student; while its weights are not shipped (``models/student/student.safetensors``
or ``$MAVNAV_STUDENT_MODEL``) the job says so and flies on the simulator's own depth
(``sim-truth``, diagnosis only) instead of failing.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import IO, Any

REPO = Path(__file__).resolve().parents[1]
#: Where gcs.depth's student backend looks by default (gcs/depth/student.py: DEFAULT_STUDENT).
STUDENT_WEIGHTS = REPO / "models" / "student" / "student.safetensors"

log = logging.getLogger("main_job")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def student_available() -> bool:
    env = os.environ.get("MAVNAV_STUDENT_MODEL")
    return Path(env).exists() if env else STUDENT_WEIGHTS.is_file()


class StatusShow:
    """Relays the pilot's output: the status line in place on a terminal, everything else as lines."""

    def __init__(self, out: IO[str], log_file: IO[str]) -> None:
        self.out = out
        self.tty = out.isatty()
        self.log_file = log_file
        self._open_line = False
        self._last_plain = 0.0

    def feed(self, line: str) -> None:
        self.log_file.write(line)
        self.log_file.flush()
        text = line.rstrip("\n")
        if "status: " in text:
            status = text.split("status: ", 1)[1]
            if self.tty:
                self.out.write("\r\x1b[2K" + status[: max(40, os.get_terminal_size().columns - 1)])
                self._open_line = True
            elif time.monotonic() - self._last_plain >= 5.0:
                # Not a terminal (CI, a pipe): one status line every 5 s, not a flood.
                self.out.write(status + "\n")
                self._last_plain = time.monotonic()
        elif " W " in text or " E " in text or "event " in text or "summary:" in text:
            self.end_line()
            self.out.write(text + "\n")
        self.out.flush()

    def end_line(self) -> None:
        if self._open_line:
            self.out.write("\n")
            self._open_line = False


def stop_process(p: subprocess.Popen[Any], sig: int = signal.SIGTERM, wait_s: float = 20.0) -> int:
    if p.poll() is None:
        p.send_signal(sig)
        try:
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
    return int(p.returncode)


def show_summary(s: dict[str, Any], out: IO[str]) -> None:
    lat = s.get("latency_ms", {}).get("total", {})
    fr = s.get("frames", {})

    def m(v: Any) -> str:
        return "-" if v is None else f"{v:.2f} m"

    rows = [
        ("policy / depth / mode", f"{s['policy']} / {s['depth']} / {s['mode']}"),
        ("flight time", f"{s.get('flight_s') or 0:.1f} s ({s['exit_reason']})"),
        ("distance flown", m(s.get("distance_m"))),
        ("safe flight (to 1st collision)", m(s.get("safe_flight_m"))),
        ("net progress to 1st collision (max reach)", m(s.get("progress_m"))),
        ("collisions", str(s["collisions"])),
        ("decisions / commands", f"{s['decisions']} / {s['commands']}"),
        (
            "frames received / used / bad / skipped (older or mid-move)",
            " / ".join(str(fr.get(k)) for k in ("received", "processed", "dropped_bad", "skipped_stale")),
        ),
        ("latency frame->command p50 / p99", f"{lat.get('p50')} / {lat.get('p99')} ms"),
        ("took off / landed", f"{s['took_off']} / {s['landed']}"),
        ("path plot", str(s.get("plot"))),
    ]
    width = max(len(k) for k, _ in rows)
    out.write("\nflight summary\n")
    for k, v in rows:
        out.write(f"  {k:<{width}}  {v}\n")
    out.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/main_job.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="flight time after take-off (s)")
    ap.add_argument("--arena", default="hallway", help="simulator arena (default hallway)")
    ap.add_argument(
        "--seed", type=int, default=0, help="arena layout seed, passed to python -m sim (default 0)"
    )
    ap.add_argument(
        "--start-index",
        type=int,
        default=0,
        help="fixed start pose, passed to python -m sim (default 0: held-out evaluation run 0)",
    )
    ap.add_argument(
        "--policy",
        default=str(REPO / "models" / "policy" / "dppo.pt"),
        help="policy file or 'heuristic' (default: the shipped D-PPO policy, models/policy/dppo.pt)",
    )
    ap.add_argument("--depth", default="student", help="depth backend (default student)")
    ap.add_argument("--mode", default="step", choices=["step", "rc"], help="command mode")
    ap.add_argument("--out", type=Path, help="output folder (default runs/main_job/<time>)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s main_job: %(message)s", datefmt="%H:%M:%S")

    out = args.out or REPO / "runs" / "main_job" / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    depth = args.depth
    if depth == "student" and not student_available():
        log.warning(
            "student depth weights not shipped yet (%s): flying on sim-truth, the simulator's own depth "
            "(diagnosis only) instead",
            STUDENT_WEIGHTS.relative_to(REPO),
        )
        depth = "sim-truth"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zflags = ["--no-multicast"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    py = sys.executable

    sim_cmd = [py, "-m", "sim", "--arena", args.arena, "--seed", str(args.seed)]
    sim_cmd += ["--start-index", str(args.start_index), *zflags, "--listen", endpoint]
    if depth == "sim-truth":
        sim_cmd.append("--publish-depth")
    pilot_cmd = [
        py, "-m", "gcs", "fly", "--takeoff", "--duration", str(args.duration), "--out", str(out),
        "--policy", args.policy, "--depth", depth, "--mode", args.mode, *zflags, "--connect", endpoint,
    ]  # fmt: skip
    log.info("simulator: %s", " ".join(sim_cmd[1:]))
    log.info("pilot:     %s", " ".join(pilot_cmd[1:]))
    log.info("logs and results in %s", out)

    sim_log = open(out / "sim.log", "w")  # noqa: SIM115 - closed in finally
    pilot_log = open(out / "pilot.log", "w")  # noqa: SIM115 - closed in finally
    # Own sessions: a Ctrl-C at the terminal reaches only this script, which lands the vehicle
    # through the pilot before stopping the simulator (the terminal would signal all three at once).
    sim = subprocess.Popen(
        sim_cmd, cwd=REPO, env=env, stdout=sim_log, stderr=subprocess.STDOUT, start_new_session=True
    )
    pilot = subprocess.Popen(
        pilot_cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
        start_new_session=True,
    )
    show = StatusShow(sys.stdout, pilot_log)
    interrupted: list[int] = []

    def on_signal(signum: int, _f: FrameType | None) -> None:
        # The pilot lands and writes its summary on SIGTERM; the simulator stays up until it has.
        interrupted.append(signum)
        if pilot.poll() is None:
            pilot.send_signal(signal.SIGTERM)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def watch_sim() -> None:
        sim.wait()
        if pilot.poll() is None and not interrupted:
            show.end_line()
            log.error(
                "the simulator exited (status %s) during the flight; see %s", sim.returncode, out / "sim.log"
            )
            pilot.send_signal(signal.SIGTERM)

    threading.Thread(target=watch_sim, daemon=True).start()
    try:
        assert pilot.stdout is not None
        for line in pilot.stdout:
            show.feed(line)
        pilot_rc = pilot.wait()
        show.end_line()
        sim_died = sim.poll() is not None
        sim_rc = sim.returncode if sim_died else stop_process(sim)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        stop_process(pilot)
        stop_process(sim)
        sim_log.close()
        pilot_log.close()

    failures: list[str] = []
    if sim_died:
        failures.append(f"the simulator exited early (status {sim_rc})")
    elif sim_rc not in (0, -signal.SIGTERM):
        failures.append(f"the simulator ended with status {sim_rc}")
    if pilot_rc != 0:
        failures.append(f"the pilot ended with status {pilot_rc} (see {out / 'pilot.log'})")
    summary_path = out / "flight_summary.json"
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        show_summary(s, sys.stdout)
        if not s.get("took_off"):
            failures.append("the vehicle did not take off")
        if not s.get("landed"):
            failures.append("the vehicle did not land")
        if not s.get("decisions"):
            failures.append("the pilot made no decision")
    else:
        failures.append(f"no flight summary at {summary_path}")
    if interrupted:
        log.info("interrupted: the pilot landed and wrote its summary")
    if failures:
        for f in failures:
            log.error("%s", f)
        return 1
    log.info("done: %s", summary_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
