"""``python -m gcs console``: the operator's live browser console (camera, the policy's view and
its 7x7 decision, state, events, the path; take control, keyboard teleop, hover, land, emergency).

Binds 127.0.0.1 by default and prints the URL with its access token. Another address needs TLS
(``--tls-cert``/``--tls-key``): a token over plain HTTP on lab Wi-Fi can be sniffed. Without a
certificate, reach a console on another machine through an SSH tunnel instead:
``ssh -L 8470:127.0.0.1:8470 gcs-host``, then open the printed URL here. The page and its script
ship in the package (no CDN, no build step): it works offline. See :mod:`gcs.console.server` for
access, control and the page protocol.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from shared.transport import add_zenoh_args, is_loopback

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bind", default="127.0.0.1", help="address to serve on (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8470, help="port (default: 8470; 0: any free one)")
    parser.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="read the access token from FILE (default: a new random token, printed in the URL)",
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=15.0,
        help="camera frames per second to each page, newest only (default: 15)",
    )
    parser.add_argument(
        "--rc-ttl-ms",
        type=int,
        default=300,
        help="keyboard rc dead-man time: hover this long after the last renewal (default: 300; <= 1000)",
    )
    parser.add_argument("--tls-cert", type=Path, metavar="PEM", help="serve HTTPS with this certificate")
    parser.add_argument("--tls-key", type=Path, metavar="PEM", help="... and this private key")
    parser.add_argument(
        "--host-name",
        action="append",
        default=[],
        metavar="NAME",
        help="a host name the console is reached by, besides the bind address (repeatable)",
    )
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    import asyncio
    import socket
    import ssl

    from aiohttp import web

    from gcs.console.server import Console, ConsoleConfig
    from shared.lifecycle import stop_on_signals
    from shared.messages import RC_TTL_MAX_MS
    from shared.transport import ZenohOptions, keyspace_from_args, open_session

    if not 1 <= args.rc_ttl_ms <= RC_TTL_MAX_MS:
        log.error("--rc-ttl-ms %d: must be 1..%d (the wire's rc limit)", args.rc_ttl_ms, RC_TTL_MAX_MS)
        return 2
    if args.fps <= 0:
        log.error("--fps must be > 0")
        return 2
    if (args.tls_cert is None) != (args.tls_key is None):
        log.error("--tls-cert and --tls-key go together")
        return 2
    tls = args.tls_cert is not None
    if not tls and not is_loopback(args.bind):
        log.error(
            "--bind %s without TLS would send the access token in clear over the network: give "
            "--tls-cert/--tls-key, or keep 127.0.0.1 and use an SSH tunnel "
            "(ssh -L %d:127.0.0.1:%d this-host)",
            args.bind,
            args.port,
            args.port,
        )
        return 2
    token = None
    if args.token_file is not None:
        try:
            token = args.token_file.read_text().strip()
        except OSError as e:
            log.error("--token-file: %s", e)
            return 2
        if len(token) < 16:
            log.error("--token-file %s: the token must be at least 16 characters", args.token_file)
            return 2
    ssl_ctx = None
    if tls:
        ssl_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        try:
            ssl_ctx.load_cert_chain(str(args.tls_cert), str(args.tls_key))
        except (OSError, ssl.SSLError) as e:
            log.error("TLS certificate %s / key %s: %s", args.tls_cert, args.tls_key, e)
            return 2
    sock = socket.socket(socket.AF_INET6 if ":" in args.bind else socket.AF_INET)
    try:
        sock.bind((args.bind, args.port))
    except OSError as e:
        log.error("cannot serve on %s:%d: %s", args.bind, args.port, e)
        return 2
    port = sock.getsockname()[1]
    keys = keyspace_from_args(args)
    cfg = ConsoleConfig(
        bind=args.bind,
        port=port,
        vehicle=keys.vehicle,
        prefix=keys.prefix,
        fps=args.fps,
        rc_ttl_ms=args.rc_ttl_ms,
        hosts=tuple(args.host_name),
        tls=tls,
        **({"token": token} if token else {}),
    )
    stop = stop_on_signals("stopping the console")

    async def serve(console: Console) -> None:
        runner = web.AppRunner(console.app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.SockSite(runner, sock, ssl_context=ssl_ctx)
        await site.start()
        log.info("console for %s/%s at %s", cfg.prefix, cfg.vehicle, cfg.url())
        try:
            while not stop.is_set():
                await asyncio.sleep(0.2)
        finally:
            await runner.cleanup()

    with open_session(ZenohOptions.from_args(args)) as session:
        console = Console(session, cfg)
        try:
            asyncio.run(serve(console))
        finally:
            console.close()
    log.info("console stopped")
    return 0
