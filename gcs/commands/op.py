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
from typing import TYPE_CHECKING

from shared.transport import add_zenoh_args

if TYPE_CHECKING:
    from shared.keys import Keyspace
    from shared.messages import Command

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
    from shared.messages import EmergencyCmd, LandCmd, ReleaseCmd, StopCmd, TakeoffCmd
    from shared.transport import keyspace_from_args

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
    deadline = time.monotonic() + args.timeout
    try:
        return _send(args, keys, kinds[args.verb], deadline)
    except KeyboardInterrupt:
        # Ctrl-C while waiting: the command may have gone out; say that, without a traceback.
        log.error("%s: interrupted before the vehicle's answer", args.verb)
        return 130


def _send(args: argparse.Namespace, keys: Keyspace, kind: type[Command], deadline: float) -> int:
    from gcs.operator import OperatorLink
    from shared.transport import Presence, ZenohOptions, open_session, wait_matching

    with open_session(ZenohOptions.from_args(args)) as session:
        # A one-shot command holds no operator token: its latch is not a console that can die.
        link = OperatorLink(session, keys, liveliness=False)
        # Declared after the link's answer subscriber: once a state arrives, the vehicle's routes
        # to us exist, the answers' with them (an answer takes ~15 ms: sent earlier, it is lost).
        state_seen = threading.Event()
        state_sub = session.declare_subscriber(keys.state(), lambda _s: state_seen.set())
        presence = Presence(session, keys.alive_any())
        try:
            vehicles = (keys.alive("sim"), keys.alive("edge"))
            if not presence.wait_for(lambda a: any(v in a for v in vehicles), args.timeout):
                log.error(
                    "no vehicle on %s (no sim or edge liveliness) within %.0f s", keys.base, args.timeout
                )
                return EXIT_NO_ANSWER
            if not wait_matching(link.pub, max(0.1, deadline - time.monotonic())):
                log.error("the vehicle on %s does not subscribe to %s", keys.base, keys.cmd("operator"))
                return EXIT_NO_ANSWER
            if not state_seen.wait(max(0.1, deadline - time.monotonic())):
                log.error("no state from the vehicle on %s within %.0f s", keys.base, args.timeout)
                return EXIT_NO_ANSWER
            want = "accepted" if args.wait == "accepted" else "completed"
            # A take-off or landing must not be flown from a command that waited out a Wi-Fi stall.
            cmd = kind(ttl_ms=3000)
            final, dt = link.send_and_wait(cmd, want, max(0.1, deadline - time.monotonic()))
            if final is None:
                seen = ", ".join(e.code for _, e in link.answers(cmd)) or "nothing"
                log.error(
                    "%s: no %s answer from %s within %.0f s (seen: %s)",
                    args.verb,
                    want,
                    keys.base,
                    args.timeout,
                    seen,
                )
                return EXIT_NO_ANSWER
            if final.code == want:
                log.info(
                    "%s %s by %s in %.0f ms: %s", args.verb, final.code, final.origin, dt * 1000, final.text
                )
                return 0
            log.error("%s %s (%s) by %s: %s", args.verb, final.code, final.cause, final.origin, final.text)
            return EXIT_REFUSED
        finally:
            state_sub.undeclare()
            presence.close()
            link.close()
