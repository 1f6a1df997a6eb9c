"""``python -m gcs demo``: the main job (``make run``): fly the simulator closed-loop, two processes.

Starts ``python -m sim --arena hallway`` and ``python -m gcs fly --takeoff --duration 60`` as child
processes (the simulator is a program of its own: nothing of ``sim`` is imported here), joined by
this process's Zenoh router on a free loopback port with scouting off (no multicast needed, so it
also works where multicast is off). While they fly it shows a progress line built from what the
vehicle's keys carry, decoded as typed messages (``shared.messages``): the vehicle's ``state``,
the pilot's ``decision`` and every ``event/<origin>`` (the notable ones are printed as lines). The
programs' own logs go to ``sim.log`` and ``pilot.log`` in ``--out``; nothing here reads them
but to show their last line when a program failed. At the end it prints the flight summary (the
pilot's ``flight_summary.json``) and writes ``demo.json``: what this process saw on the keys.

The policy is the shipped D-PPO policy, flown with the pilot's reflex on the shipped metric student
depth network (``--no-reflex``: without the reflex, on the relative student). ``--seed`` and
``--start-index`` are the simulator's layout seed and fixed start pose: the default 0/0 is run 0
of the held-out evaluation.

Ctrl-C (or SIGTERM) at any moment: the pilot is told to land and write its summary, then the
simulator is stopped; a second Ctrl-C stops waiting for the landing. No child outlives it.

Exit status: 0 both programs ran, the vehicle took off, flew and landed, and the summary was
written; 1 a program failed or the flight did not happen; 2 bad input (here, or refused by the
simulator or the pilot before the flight); 130 interrupted by Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal, Protocol

from gcs.assets import shipped_policy
from gcs.depth import DepthName
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args
from shared.lifecycle import die_with_parent

if TYPE_CHECKING:
    import zenoh

    from shared.keys import Keyspace
    from shared.messages import Decision, Event, State

log = logging.getLogger(__name__)

DEFAULT_DURATION_S = 60.0
DEFAULT_ARENA = "hallway"
#: Where runs go unless ``--out`` says otherwise: one folder per run, named by its UTC start time.
DEFAULT_OUT_ROOT = Path("runs") / "main_job"
#: Exit statuses (module docstring).
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
#: After the first Ctrl-C the pilot lands (a few seconds in the simulator); past this, with the
#: vehicle still flying, it is told again (it then stops waiting for the landing), and killed
#: ``KILL_AFTER_S`` later.
LAND_WAIT_S = 15.0
#: Once the vehicle is down the pilot only writes its summary and plot (seconds on a busy CPU):
#: it is given this long from the landing before it is told again.
FINISH_WAIT_S = 30.0
KILL_AFTER_S = 3.0
#: The simulator is stopped last, once the pilot has gone (it has the vehicle to land).
SIM_STOP_S = 5.0
#: Not a terminal (CI, a pipe): a progress line every this many seconds and at each phase change.
PLAIN_PERIOD_S = 5.0
#: Events that come with every move (or are chatter): counted, not printed.
QUIET_EVENTS = frozenset({"accepted", "completed", "rc_scaled", "sender_session", "info"})
#: Two collision reports (state flag, event) within this long are one collision, as the pilot counts.
COLLISION_MERGE_S = 1.0


@dataclass(frozen=True)
class DemoConfig:
    """What ``gcs demo`` is told; its command line (``shared.dataclass_cli``)."""

    #: Flight time after take-off (s).
    duration: float = field(default=DEFAULT_DURATION_S, metadata={"metavar": "S"})
    #: Simulator arena, passed to python -m sim.
    arena: str = DEFAULT_ARENA
    #: Arena layout seed, passed to python -m sim.
    seed: int = 0
    #: Fixed start pose, passed to python -m sim (0: held-out evaluation run 0).
    start_index: int = 0
    #: Policy file or 'heuristic'.
    policy: str = field(
        default=str(shipped_policy()),
        metadata={
            "metavar": "PATH|heuristic",
            "help_default": "the shipped D-PPO policy, models/policy/dppo.pt",
        },
    )
    #: Depth backend of the pilot.
    depth: DepthName = "student"
    #: Command mode.
    mode: Literal["step", "rc"] = "step"
    #: The pilot's reflex (python -m gcs fly --reflex): no move into what the metric depth shows,
    #: a turn in place when every move is blocked; the depth is then the metric student.
    reflex: bool = True
    #: Output folder.
    out: Path | None = field(
        default=None,
        metadata={
            "metavar": "DIR",
            "help_default": f"{DEFAULT_OUT_ROOT}/<UTC time>, under the current folder",
        },
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_args(parser, DemoConfig)


# ---------------------------------------------------------------- what the keys say


class FlightView:
    """The flight as seen on the vehicle's keys: state, decisions, events (thread-safe).

    Every sample is decoded as its type (``MessageInbox``: bad ones are counted and dropped);
    distance and collisions are counted as the pilot counts them (the horizontal path while
    flying; a rising edge of ``collided`` or a ``collision`` event, merged within 1 s)."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        from shared.keys import PAYLOAD_LIMITS
        from shared.messages import Decision, DropCounter, Event, State, decode
        from shared.transport import MessageInbox, Presence

        self.keys = keys
        self.t0 = time.monotonic()
        self._lock = threading.Lock()
        self.state: State | None = None
        self.states = 0
        self.ever_flew = False
        self.t_fly: float | None = None
        self.t_land: float | None = None
        self.distance_m = 0.0
        self._last_xy: tuple[float, float] | None = None
        self._collided = False
        self._last_collision: float | None = None
        self.collisions = 0
        self.decisions = 0
        self._latency: deque[float] = deque(maxlen=50)
        self.holding = False
        self.event_counts: Counter[str] = Counter()
        self._to_show: deque[tuple[float, str, Event]] = deque(maxlen=1000)
        self.drops = DropCounter("demo", log)
        self.presence = Presence(session, keys.alive_any())
        self._inboxes = [
            MessageInbox(
                session,
                keys.state(),
                lambda b: decode(b, State, PAYLOAD_LIMITS["state"]),
                self._on_state,
                self.drops,
                "state_",
            ),
            MessageInbox(
                session,
                keys.decision(),
                lambda b: decode(b, Decision, PAYLOAD_LIMITS["decision"]),
                self._on_decision,
                self.drops,
                "decision_",
            ),
            MessageInbox(
                session,
                keys.event_any(),
                lambda b: decode(b, Event, PAYLOAD_LIMITS["event"]),
                self._on_event,
                self.drops,
                "event_",
            ),
        ]

    def _collision(self, now: float) -> None:
        # Under the lock.
        if self._last_collision is None or now - self._last_collision >= COLLISION_MERGE_S:
            self.collisions += 1
        self._last_collision = now

    def _on_state(self, st: State, _sample: Any) -> None:
        now = time.monotonic()
        with self._lock:
            self.state = st
            self.states += 1
            if st.collided and not self._collided:
                self._collision(now)
            self._collided = bool(st.collided)
            if not st.flying:
                self._last_xy = None
                if self.ever_flew and self.t_land is None:
                    self.t_land = now
                return
            self.t_land = None
            if not self.ever_flew:
                self.ever_flew, self.t_fly = True, now
            if st.pose_m is not None:
                xy = (st.pose_m[0], st.pose_m[1])
                if self._last_xy is not None:
                    self.distance_m += math.hypot(xy[0] - self._last_xy[0], xy[1] - self._last_xy[1])
                self._last_xy = xy

    def _on_decision(self, d: Decision, _sample: Any) -> None:
        with self._lock:
            self.decisions += 1
            total = d.latency_ms.get("total")
            if total is not None:
                self._latency.append(total)

    def _on_event(self, ev: Event, sample: Any) -> None:
        # The key names the origin (access control can vouch for it); the field only repeats it.
        origin = self.keys.event_origin(str(sample.key_expr)) or ev.origin or "?"
        now = time.monotonic()
        with self._lock:
            self.event_counts[ev.code] += 1
            if ev.code == "collision":
                self._collision(now)
            elif ev.code == "pilot_hold":
                self.holding = True
            elif ev.code == "pilot_resume":
                self.holding = False
            if ev.code not in QUIET_EVENTS:
                self._to_show.append((now - self.t0, origin, ev))

    def take_events(self) -> list[tuple[float, str, Event]]:
        with self._lock:
            out = list(self._to_show)
            self._to_show.clear()
        return out

    def flying(self) -> bool:
        with self._lock:
            return self.state is not None and self.state.flying

    def alive(self, role: str) -> bool:
        return f"{self.keys.base}/alive/{role}" in self.presence.alive()

    def phase(self, stopping: bool) -> str:
        with self._lock:
            flying = self.state is not None and self.state.flying
            ever, have_state = self.ever_flew, self.state is not None
        if stopping:
            return "landing" if flying else "stopping"
        if flying:
            return "flying"
        if ever:
            return "landed"
        if not have_state or not self.alive("sim"):
            return "starting the simulator"
        if not self.alive("pilot"):
            return "simulator up, loading the pilot (depth, policy, warm-up)"
        return "taking off"

    def line(self, stopping: bool) -> str:
        """The progress line: at most 80 columns."""
        now = time.monotonic()
        phase = self.phase(stopping)
        head = f"t={now - self.t0:4.0f}s {phase}"
        with self._lock:
            if not self.ever_flew:
                return head
            lat = sorted(self._latency)
            # Decisions per second of flight (in step mode one waits 1-2 s for its move, so a
            # per-second count would flicker between 0 and 1); it stops counting at the landing.
            end = self.t_land if self.t_land is not None else now
            flown = max(end - self.t_fly, 1e-6) if self.t_fly is not None else None
            rate = f" ({self.decisions / flown:.1f}/s)" if flown else ""
            p50 = f"{lat[len(lat) // 2]:.0f}ms" if lat else "-"
            return (
                f"{head} dec {self.decisions}{rate} lat {p50} dist {self.distance_m:.1f}m "
                f"coll {self.collisions} hold {'yes' if self.holding else '-'}"
            )

    def report(self) -> dict[str, Any]:
        with self._lock:
            return {
                "states": self.states,
                "decisions": self.decisions,
                "took_off": self.ever_flew,
                "landed_at_end": self.state is not None and not self.state.flying,
                "distance_m": round(self.distance_m, 3),
                "collisions": self.collisions,
                "events": dict(self.event_counts),
                "dropped": dict(self.drops.counts),
            }

    def close(self) -> None:
        for inbox in self._inboxes:
            inbox.close()
        self.presence.close()


# ---------------------------------------------------------------- showing it


class Display:
    """The progress line in place on a terminal (a line every 5 s and at each phase change
    elsewhere); event lines and messages end it first, so they never land inside it."""

    def __init__(self, out: IO[str]) -> None:
        self.out = out
        self.tty = out.isatty()
        self._open = False
        self._last_plain = -math.inf
        self._last_phase = ""
        self._last_line = ""

    def progress(self, line: str, phase: str) -> None:
        if self.tty:
            if line == self._last_line and self._open:
                return
            self._last_line = line
            width = max(40, os.get_terminal_size(self.out.fileno()).columns - 1)
            self.out.write("\r\x1b[2K" + line[:width])
            self._open = True
        elif phase != self._last_phase or time.monotonic() - self._last_plain >= PLAIN_PERIOD_S:
            # The closing line only when it tells something new (not the landed line again, later).
            body = line.split("s ", 1)[-1]
            if phase != "end" or body != self._last_line:
                self.out.write(line + "\n")
                self._last_plain = time.monotonic()
            self._last_line = body
        self._last_phase = phase
        self.out.flush()

    def say(self, text: str) -> None:
        self.end_line()
        self.out.write(text + "\n")
        self.out.flush()

    def event(self, t: float, origin: str, ev: Event) -> None:
        words = f" - {ev.text}" if ev.text else ""
        cause = f" [{ev.cause}]" if ev.cause else ""
        self.say(f"  {t:6.1f}s {origin}: {ev.code}{cause}{words}")

    def end_line(self) -> None:
        if self._open:
            self.out.write("\n")
            self.out.flush()
            self._open = False


def _reflex_counts(counts: dict[str, int] | None) -> str:
    if not counts:
        return "off"
    return " / ".join(str(counts.get(k, 0)) for k in ("pass", "veto", "turn", "forced"))


def show_summary(s: dict[str, Any], out: IO[str]) -> None:
    """The pilot's flight summary (``flight_summary.json``) as a table for people."""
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
        ("reflex pass / veto / turn / forced", _reflex_counts(s.get("reflex"))),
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


def _last_line(path: Path) -> str:
    """The last non-empty line of a program's log, shown to a person when that program failed."""
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


# ---------------------------------------------------------------- the children


class Child:
    """One child program in its own session (a terminal's Ctrl-C reaches only this process,
    which lands the vehicle through the pilot before it stops the simulator)."""

    def __init__(self, name: str, argv: list[str], log_path: Path) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}
        # Its own session (Ctrl-C reaches this process only), ended by the kernel if this one is
        # killed outright (kill -9: nobody would land the vehicle or stop the simulator).
        self.proc = subprocess.Popen(
            argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )

    @property
    def rc(self) -> int | None:
        return self.proc.poll()

    def signal(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, wait_s: float) -> int:
        """SIGTERM, then SIGKILL after ``wait_s``; returns the exit status (negative: a signal)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                log.warning("%s still running %.0f s after SIGTERM: killing it", self.name, wait_s)
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return int(self.proc.returncode)


class Signalled(Protocol):
    """What :class:`Ending` needs of the pilot (a :class:`Child`; a fake in tests)."""

    def signal(self, sig: int = signal.SIGTERM) -> None: ...


class Ending:
    """Ends the pilot in steps: SIGTERM (it lands and writes its summary); SIGTERM again at a
    second Ctrl-C, or when the vehicle still flies ``LAND_WAIT_S`` later, or the pilot still runs
    ``FINISH_WAIT_S`` after the landing (it stops waiting for the landing); then SIGKILL
    ``KILL_AFTER_S`` later. The simulator stays up until the pilot has gone."""

    def __init__(self, pilot: Signalled) -> None:
        self.pilot = pilot
        self.told = 0
        self._next_at = math.inf
        self._landed_at: float | None = None

    def tell(self) -> None:
        self.told += 1
        if self.told <= 2:
            self.pilot.signal(signal.SIGTERM)
            self._next_at = time.monotonic() + (LAND_WAIT_S if self.told == 1 else KILL_AFTER_S)
        else:
            self.pilot.signal(signal.SIGKILL)
            self._next_at = math.inf

    def tick(self, landed: bool) -> None:
        """``landed``: the vehicle flew and is down now."""
        now = time.monotonic()
        if self.told == 1 and landed and self._landed_at is None:
            # Down: what is left is the summary, which must not be cut short by the landing's clock.
            self._landed_at = now
            self._next_at = now + FINISH_WAIT_S
        if now >= self._next_at:
            if self.told == 1:
                log.warning("the pilot is still running after SIGTERM: telling it again")
            self.tell()


# ---------------------------------------------------------------- the job


def _check(args: DemoConfig) -> str | None:
    """Why the arguments cannot fly (one line), or None."""
    if not (args.duration > 0 and math.isfinite(args.duration)):
        return f"--duration {args.duration:g}: must be a positive number of seconds"
    if args.start_index < 0:
        return f"--start-index {args.start_index}: must be 0 or more"
    if args.policy != "heuristic" and not Path(args.policy).is_file():
        return f"--policy {args.policy}: no such file (a policy .pt/.zip, or 'heuristic')"
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        return f"--out {args.out}: exists and is not a folder"
    return None


def run(ns: argparse.Namespace) -> int:
    from shared.keys import Keyspace
    from shared.lifecycle import stop_on_signals
    from shared.transport import ZenohOptions, free_port, open_session

    # First: a Ctrl-C from here on ends in the clean path below (children stopped, session closed).
    stop = stop_on_signals("landing the vehicle and stopping (send it again not to wait for the landing)")
    args = dataclass_from_args(DemoConfig, ns)
    why = _check(args)
    if why is not None:
        log.error("%s", why)
        return EXIT_USAGE
    out: Path = (args.out or DEFAULT_OUT_ROOT / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zflags = ["--no-multicast", "--connect", endpoint]
    py = sys.executable
    sim_cmd = [py, "-m", "sim", "--arena", args.arena, "--seed", str(args.seed)]
    sim_cmd += ["--start-index", str(args.start_index), *zflags]
    if args.depth == "sim-truth":
        sim_cmd.append("--publish-depth")
    pilot_cmd = [
        py, "-m", "gcs", "fly", "--takeoff", "--duration", str(args.duration), "--out", str(out),
        "--policy", args.policy, "--depth", args.depth, "--mode", args.mode, *zflags,
    ]  # fmt: skip
    pilot_cmd.append("--reflex" if args.reflex else "--no-reflex")
    display = Display(sys.stdout)
    # This process is the router both programs connect to (as zenohd would be): nothing else to run.
    session = open_session(ZenohOptions(mode="router", listen=[endpoint], multicast=False))
    view = FlightView(session, Keyspace())
    log.info("simulator: %s", " ".join(sim_cmd[1:]))
    log.info("pilot:     %s", " ".join(pilot_cmd[1:]))
    log.info("logs and results in %s", out)
    log.info("watch it: python -m gcs console --no-multicast --connect %s", endpoint)
    children: list[Child] = []
    interrupts = 0
    sim_rc: int | None = None
    pilot_rc: int | None = None
    sim_died = False
    try:
        sim = Child("simulator", sim_cmd, out / "sim.log")
        children.append(sim)
        pilot = Child("pilot", pilot_cmd, out / "pilot.log")
        children.append(pilot)
        ending = Ending(pilot)
        while pilot.rc is None:
            if stop.wait(0.2):
                stop.clear()
                interrupts += 1
                ending.tell()
            ending.tick(view.ever_flew and not view.flying())
            if sim.rc is not None and not sim_died:
                sim_died = True
                if view.ever_flew and not interrupts:
                    # In flight: say at once why the pilot is being stopped (before, the verdict says it).
                    display.end_line()
                    log.error("the simulator exited during the flight (status %s)", sim.rc)
                if not ending.told:
                    ending.tell()
            for t, origin, ev in view.take_events():
                display.event(t, origin, ev)
            stopping = ending.told > 0
            display.progress(view.line(stopping), view.phase(stopping))
        for t, origin, ev in view.take_events():
            display.event(t, origin, ev)
        display.progress(view.line(ending.told > 0), "end")
        display.end_line()
    finally:
        # Reverse order: the pilot (it lands the vehicle) before the simulator under it.
        rcs = {c.name: c.stop(LAND_WAIT_S if c.name == "pilot" else SIM_STOP_S) for c in reversed(children)}
        pilot_rc, sim_rc = rcs.get("pilot"), rcs.get("simulator")
        report = view.report()
        view.close()
        session.close()
    report.update(
        {
            "interrupted": interrupts > 0,
            "pilot_status": pilot_rc,
            "simulator_status": sim_rc,
            "endpoint": endpoint,
        }
    )
    (out / "demo.json").write_text(json.dumps(report, indent=2) + "\n")
    return _verdict(out, pilot_rc, sim_rc, sim_died, interrupts > 0, display)


def _verdict(
    out: Path, pilot_rc: int | None, sim_rc: int | None, sim_died: bool, interrupted: bool, display: Display
) -> int:
    """Show the summary and say how the job went; returns the exit status."""
    summary_path = out / "flight_summary.json"
    s: dict[str, Any] | None = None
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        show_summary(s, sys.stdout)
    if interrupted:
        done = "the pilot landed and wrote its summary" if s and s.get("landed") else "stopped"
        log.info("interrupted: %s; both programs have exited", done)
        return EXIT_INTERRUPTED
    if not s or not s.get("took_off"):
        # Refused before the flight (a bad arena, a bad policy file): the program's own last word.
        for name, rc, path in (
            ("simulator", sim_rc, out / "sim.log"),
            ("pilot", pilot_rc, out / "pilot.log"),
        ):
            if rc == EXIT_USAGE:
                log.error("the %s refused its arguments: %s", name, _last_line(path) or f"see {path}")
                return EXIT_USAGE
    failures: list[str] = []
    if sim_died:
        last = _last_line(out / "sim.log") or "no output"
        failures.append(f"the simulator exited early (status {sim_rc}; {out / 'sim.log'}: {last})")
    elif sim_rc not in (0, -signal.SIGTERM):
        failures.append(f"the simulator ended with status {sim_rc} (see {out / 'sim.log'})")
    if pilot_rc != 0:
        failures.append(f"the pilot ended with status {pilot_rc} (see {out / 'pilot.log'})")
    if s is None:
        failures.append(f"no flight summary at {summary_path}")
    else:
        if not s.get("took_off"):
            failures.append("the vehicle did not take off")
        if not s.get("landed"):
            failures.append("the vehicle did not land")
        if not s.get("decisions"):
            failures.append("the pilot made no decision")
    display.end_line()
    if failures:
        for f in failures:
            log.error("%s", f)
        return EXIT_FAILED
    log.info("done: %s", summary_path)
    return 0
