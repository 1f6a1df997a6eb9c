"""``python -m gcs op takeoff|land|stop|emergency|release``: one operator command, for scripts.

Sends the command on ``cmd/operator`` (its own session, seq 1) and waits for the vehicle's typed
answer naming it (``shared.events``: matched by source, session and seq, never by text):

- ``--wait accepted`` (default): exit 0 when the vehicle accepted it;
- ``--wait done``: exit 0 when it completed (the Tello says ``ok`` only when a take-off or landing
  ends; stop, emergency and release complete at once).

Exit 1 with the cause and the vehicle's words when it is refused or interrupted, 3 when no vehicle
or no answer came within ``--timeout``, 2 on bad usage. Any operator command but ``release``
takes control from the pilot (the latch) until ``release``. ``emergency`` cuts the motors (the
drone falls): it needs ``--yes``.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

from shared.transport import add_zenoh_args

log = logging.getLogger(__name__)

VERBS = ("takeoff", "land", "stop", "emergency", "release")
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_NO_ANSWER = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("verb", choices=VERBS, help="the operator command")
    parser.add_argument(
        "--wait",
        choices=("accepted", "done"),
        default="accepted",
        help="exit 0 once the vehicle accepted the command, or once it completed it (default: accepted)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="give up (exit 3) after this long without a vehicle or an answer (default: 10; "
        "a take-off or landing takes a few seconds to be done)",
    )
    parser.add_argument("--yes", action="store_true", help="confirm an emergency (motors off: it falls)")
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    from shared.messages import (
        Command,
        EmergencyCmd,
        Event,
        LandCmd,
        MessageError,
        ReleaseCmd,
        StopCmd,
        TakeoffCmd,
        decode,
        encode,
        new_session_id,
        now_ns,
    )
    from shared.transport import (
        Presence,
        ZenohOptions,
        declare_control_publisher,
        keyspace_from_args,
        open_session,
        wait_matching,
    )

    if args.timeout <= 0:
        log.error("--timeout must be > 0, got %s", args.timeout)
        return EXIT_USAGE
    if args.verb == "emergency" and not args.yes:
        log.error("emergency cuts the motors and the drone falls: confirm with --yes")
        return EXIT_USAGE
    kinds: dict[str, type[Command]] = {
        "takeoff": TakeoffCmd,
        "land": LandCmd,
        "stop": StopCmd,
        "emergency": EmergencyCmd,
        "release": ReleaseCmd,
    }
    keys = keyspace_from_args(args)
    # A take-off or landing must not be flown from a command that waited out a Wi-Fi stall.
    cmd = kinds[args.verb](session=new_session_id(), seq=1, ttl_ms=3000)
    answers: list[tuple[float, Event]] = []
    got = threading.Condition()

    def on_event(sample: object) -> None:
        try:
            ev = decode(sample.payload.to_bytes(), Event)  # type: ignore[attr-defined]
        except MessageError:
            return
        if ev.answers(cmd, "operator"):
            with got:
                answers.append((time.monotonic(), ev))
                got.notify_all()

    deadline = time.monotonic() + args.timeout
    with open_session(ZenohOptions.from_args(args)) as session:
        sub = session.declare_subscriber(keys.event_any(), on_event)
        # Declared after the event subscriber: once a state arrives, the vehicle's routes to us
        # exist, the events' with them (an answer takes ~15 ms: sent earlier, it would be lost).
        state_seen = threading.Event()
        state_sub = session.declare_subscriber(keys.state(), lambda _s: state_seen.set())
        presence = Presence(session, keys.alive_any())
        pub = declare_control_publisher(session, keys.cmd("operator"))
        vehicles = (keys.alive("sim"), keys.alive("edge"))
        if not presence.wait_for(lambda a: any(v in a for v in vehicles), args.timeout):
            log.error("no vehicle on %s (no sim or edge liveliness) within %.0f s", keys.base, args.timeout)
            return EXIT_NO_ANSWER
        if not wait_matching(pub, max(0.1, deadline - time.monotonic())):
            log.error("the vehicle on %s does not subscribe to %s", keys.base, keys.cmd("operator"))
            return EXIT_NO_ANSWER
        if not state_seen.wait(max(0.1, deadline - time.monotonic())):
            log.error("no state from the vehicle on %s within %.0f s", keys.base, args.timeout)
            return EXIT_NO_ANSWER
        state_sub.undeclare()
        cmd.stamp_ns = now_ns()
        t0 = time.monotonic()
        pub.put(encode(cmd))
        want = "accepted" if args.wait == "accepted" else "completed"
        try:
            with got:
                while True:
                    final = next(
                        (ev for _, ev in answers if ev.code in (want, "refused", "interrupted")), None
                    )
                    if final is not None:
                        break
                    left = deadline - time.monotonic()
                    if left <= 0:
                        seen = [ev.code for _, ev in answers]
                        log.error(
                            "%s: no %s answer from %s within %.0f s (seen: %s)",
                            args.verb,
                            want,
                            keys.base,
                            args.timeout,
                            ", ".join(seen) or "nothing",
                        )
                        return EXIT_NO_ANSWER
                    got.wait(left)
            at = next(t for t, ev in answers if ev is final)
            ms = (at - t0) * 1000.0
            if final.code == want:
                log.info("%s %s by %s in %.0f ms: %s", args.verb, final.code, final.origin, ms, final.text)
                return 0
            log.error("%s %s (%s) by %s: %s", args.verb, final.code, final.cause, final.origin, final.text)
            return EXIT_REFUSED
        finally:
            sub.undeclare()
            presence.close()
            pub.undeclare()
