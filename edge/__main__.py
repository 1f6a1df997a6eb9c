"""``python -m edge``: relay between a Tello and Zenoh, with failsafes."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading

import zenoh

from edge.failsafe import FailsafeConfig
from edge.relay import Edge, EdgeConfig
from edge.tello import PortInUseError, TelloConfig
from shared.camera import jpeg_quality_problem
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args, flag_of
from shared.lifecycle import stop_on_signals
from shared.logs import setup_logging
from shared.transport import (
    PeerTimeout,
    ZenohOptions,
    add_zenoh_args,
    is_loopback,
    is_secured,
    keyspace_from_args,
    open_session,
    wait_for_peers,
)

log = logging.getLogger("edge")


#: TelloConfig's flags are ``--tello-*`` (``ip`` is ``--tello-ip``), read back with the same prefix.
TELLO_PREFIX = "tello_"

# Fields kept off the command line, each for a reason:
# - TelloConfig local_ip, timeout_s, settle_s, settle_max_s, and EdgeConfig takeoff_timeout_s,
#   max_reject_events_hz: the SDK link's timing and the refusal events' rate, tuned to the Tello
#   and never flags; as flags they would offer only ways to break the link (a 0 s takeoff timeout
#   fails every takeoff), nothing a flight needs.
# - FailsafeConfig preflight_state_age_s, preflight_video_age_s: they would sit under the
#   failsafe group's "0 switches a rule off", where 0 refuses every takeoff instead.
# - FailsafeConfig require_video: derived from EdgeConfig.video (--no-video), see config_from_args.
TELLO_SKIP = ("local_ip", "timeout_s", "settle_s", "settle_max_s")
EDGE_SKIP = ("takeoff_timeout_s", "max_reject_events_hz")
FAILSAFE_SKIP = ("preflight_state_age_s", "preflight_video_age_s", "require_video")


def build_parser() -> argparse.ArgumentParser:
    """The edge's flags: TelloConfig, EdgeConfig and FailsafeConfig are the CLI (their ``#:``
    comments the help, their defaults the defaults); the rest is not configuration of the relay."""
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m edge", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="-vv: debug logging")
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="fly a Tello that is not on this machine without the secure Zenoh profile "
        "(anyone on the Zenoh network could then command it)",
    )
    add_dataclass_args(
        parser.add_argument_group("tello link"), TelloConfig, skip=TELLO_SKIP, prefix=TELLO_PREFIX
    )
    add_dataclass_args(parser.add_argument_group("relay"), EdgeConfig, skip=EDGE_SKIP)
    add_dataclass_args(
        parser.add_argument_group("failsafes (0 switches a rule off)"), FailsafeConfig, skip=FAILSAFE_SKIP
    )
    add_zenoh_args(parser)
    return parser


def config_from_args(args: argparse.Namespace) -> EdgeConfig:
    """The configs' defaults with every flag given replacing its field."""
    edge = dataclass_from_args(EdgeConfig, args)
    tello = dataclass_from_args(TelloConfig, args, prefix=TELLO_PREFIX)
    # require_video is no flag of its own: an edge that asks for no video (--no-video) must not
    # wait for video before a takeoff, and one that relays video must; one switch says both.
    failsafe = dataclasses.replace(dataclass_from_args(FailsafeConfig, args), require_video=edge.video)
    return dataclasses.replace(edge, tello=tello, failsafe=failsafe)


def config_error(cfg: EdgeConfig) -> str | None:
    """What is wrong with a configuration no socket or encoder should see, in one line (else None)."""
    for name in ("cmd_port", "state_port", "video_port", "local_cmd_port"):
        port = getattr(cfg.tello, name)
        if not 0 <= port <= 65535:
            return f"{flag_of(name, TELLO_PREFIX)} {port} is not a port (0..65535)"
    if problem := jpeg_quality_problem(cfg.jpeg_quality):
        return f"{flag_of('jpeg_quality')} {problem}"
    return None


def _warn_without_peers(session: zenoh.Session, timeout_s: float = 10.0) -> None:
    """The edge keeps its failsafes running without a GCS, but an unreachable or refusing
    router (Zenoh opens a peer session with zero peers when authentication fails) is said loudly."""
    try:
        wait_for_peers(session, timeout_s, "the router or the GCS")
    except PeerTimeout as e:
        log.error("%s", e)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    if (why := config_error(cfg)) is not None:
        log.error("%s", why)  # before any socket opens: a port out of range is no traceback
        return 2
    opts = ZenohOptions.from_args(args)
    try:
        conf = opts.to_config()
    except (FileNotFoundError, zenoh.ZError) as e:
        log.error("Zenoh configuration: %s", e)
        return 2
    if not is_loopback(cfg.tello.ip) and not is_secured(conf) and not args.insecure:
        # A real drone (or any remote Tello) behind an open Zenoh network: anyone on that network
        # could fly it. Say so and refuse, unless the user says they mean it.
        log.error(
            "--tello-ip %s is not this machine and the Zenoh session is not the secure profile "
            "(a client-mode mTLS session to a router, docs/deployment.md): any peer on the network "
            "could fly the drone. Use the secure profile, or --insecure to fly it anyway",
            cfg.tello.ip,
        )
        return 2
    stop = stop_on_signals("stopping the edge")
    try:
        session = open_session(opts)
    except zenoh.ZError as e:
        # Client mode fails here when the router refuses us (a wrong certificate, say): say so.
        log.error("cannot open the Zenoh session (%s): check --connect, the router, and TLS certificates", e)
        return 1
    with session:
        if opts.connect:
            threading.Thread(target=_warn_without_peers, args=(session,), daemon=True).start()
        try:
            edge = Edge(session, keyspace_from_args(args), cfg).start()
        except PortInUseError as e:
            log.error("%s", e.strerror)
            return 2
        try:
            edge.run(stop)
        finally:
            edge.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
