"""``python -m edge``: relay between a Tello and Zenoh, with failsafes."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

import zenoh

from edge.failsafe import FailsafeConfig
from edge.relay import Edge, EdgeConfig
from edge.tello import PortInUseError, TelloConfig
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m edge", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("--tello-ip", default="192.168.10.1")
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="fly a Tello that is not on this machine without the secure Zenoh profile "
        "(anyone on the Zenoh network could then command it)",
    )
    parser.add_argument("--tello-cmd-port", type=int, default=8889)
    parser.add_argument("--tello-state-port", type=int, default=8890)
    parser.add_argument("--tello-video-port", type=int, default=11111)
    t = parser.add_argument_group("tello link")
    t.add_argument("--tello-local-port", type=int, default=0, help="local command socket port (0: any)")
    t.add_argument("--bind-ip", default="0.0.0.0", help="address the state and video sockets listen on")
    t.add_argument("--no-video", action="store_true", help="do not ask for or relay video")
    t.add_argument("--jpeg-quality", type=int, default=85, help="JPEG quality of the relayed frames (1..100)")
    e = EdgeConfig()
    t.add_argument(
        "--video-stall-s",
        type=float,
        default=e.video_stall_s,
        help="no video datagram for this long while state arrives (or no picture for 4x as long): "
        "rebuild the video receiver and re-send streamon (s; 0: never)",
    )
    t.add_argument(
        "--video-restart-max-s",
        type=float,
        default=e.video_restart_max_s,
        help="while video stays away, restarts back off (x2) up to this interval (s)",
    )
    t.add_argument(
        "--takeover-s",
        type=float,
        default=e.takeover_s,
        help="a drone read airborne this long at start is taken over as flying, without a takeoff (s)",
    )
    d = FailsafeConfig()
    f = parser.add_argument_group("failsafes (0 switches a rule off)")
    f.add_argument("--rc-max", type=int, default=d.rc_max, help="largest |stick| relayed (rc is scaled down)")
    f.add_argument("--pilot-hover-s", type=float, default=d.pilot_hover_s, help="pilot silent: hover (s)")
    f.add_argument("--pilot-land-s", type=float, default=d.pilot_land_s, help="pilot silent this long: land")
    f.add_argument(
        "--operator-hover-s", type=float, default=d.operator_hover_s, help="operator latched and gone: hover"
    )
    f.add_argument(
        "--operator-land-s", type=float, default=d.operator_land_s, help="operator latched and gone: land"
    )
    f.add_argument("--battery-land-pct", type=float, default=d.battery_land_pct, help="land at this battery")
    f.add_argument(
        "--preflight-battery-pct", type=float, default=d.preflight_battery_pct, help="no takeoff below this"
    )
    f.add_argument(
        "--preflight-max-temp-c", type=float, default=d.preflight_max_temp_c, help="no takeoff above"
    )
    f.add_argument("--max-height-cm", type=float, default=d.max_height_cm, help="height envelope (cm)")
    f.add_argument("--max-flight-s", type=float, default=d.max_flight_s, help="land after this flight time")
    f.add_argument("--collision-accel-mg", type=float, default=d.collision_accel_mg, help="jolt threshold")
    f.add_argument("--collision-tilt-deg", type=float, default=d.collision_tilt_deg, help="tilt threshold")
    f.add_argument("--link-timeout-s", type=float, default=d.link_timeout_s, help="state silence = link lost")
    f.add_argument("--keepalive-s", type=float, default=d.keepalive_s, help="keep-alive period in flight")
    add_zenoh_args(parser)
    return parser


def config_from_args(args: argparse.Namespace) -> EdgeConfig:
    fs = FailsafeConfig(
        rc_max=args.rc_max,
        pilot_hover_s=args.pilot_hover_s,
        pilot_land_s=args.pilot_land_s,
        operator_hover_s=args.operator_hover_s,
        operator_land_s=args.operator_land_s,
        battery_land_pct=args.battery_land_pct,
        preflight_battery_pct=args.preflight_battery_pct,
        preflight_max_temp_c=args.preflight_max_temp_c,
        require_video=not args.no_video,
        max_height_cm=args.max_height_cm,
        max_flight_s=args.max_flight_s,
        collision_accel_mg=args.collision_accel_mg,
        collision_tilt_deg=args.collision_tilt_deg,
        link_timeout_s=args.link_timeout_s,
        keepalive_s=args.keepalive_s,
    )
    tello = TelloConfig(
        ip=args.tello_ip,
        cmd_port=args.tello_cmd_port,
        state_port=args.tello_state_port,
        video_port=args.tello_video_port,
        local_cmd_port=args.tello_local_port,
    )
    return EdgeConfig(
        tello=tello,
        failsafe=fs,
        video=not args.no_video,
        jpeg_quality=args.jpeg_quality,
        bind_ip=args.bind_ip,
        video_stall_s=args.video_stall_s,
        video_restart_max_s=args.video_restart_max_s,
        takeover_s=args.takeover_s,
    )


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
    opts = ZenohOptions.from_args(args)
    try:
        conf = opts.to_config()
    except (FileNotFoundError, zenoh.ZError) as e:
        log.error("Zenoh configuration: %s", e)
        return 2
    if not is_loopback(args.tello_ip) and not is_secured(conf) and not args.insecure:
        # A real drone (or any remote Tello) behind an open Zenoh network: anyone on that network
        # could fly it. Say so and refuse, unless the user says they mean it.
        log.error(
            "--tello-ip %s is not this machine and the Zenoh session is not the secure profile "
            "(a client-mode mTLS session to a router, docs/deployment.md): any peer on the network "
            "could fly the drone. Use the secure profile, or --insecure to fly it anyway",
            args.tello_ip,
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
