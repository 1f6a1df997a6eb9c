"""The operator console's web server (aiohttp): one page, one websocket per page, operator commands.

Access: every request needs the console's token (``?token=`` once; the page then holds it in a
cookie that is HttpOnly and SameSite=Strict), a ``Host`` this console answers to, and, where the
browser sends one, an ``Origin`` that is this console's own. Browsers apply no CORS check to
websockets, so without the Origin check any page the operator opens could drive the drone through
ws://127.0.0.1; the websocket therefore requires an Origin and it must match. Anything else: 403.

Control: one page at a time holds control ("Take control" sends an operator ``stop``, which makes
the vehicle latch the pilot out); it alone may take off, land, release and fly by keyboard
(operator ``rc`` with a short ttl, renewed by the page at 10 Hz while a key is held). Hover
(``stop``) and Emergency are safety actions any page may send. A page that closes while it holds
control and sticks are not zero gets a zero ``rc`` from the server at once; the latch itself
stays with the vehicle until an operator releases it, and while it is held the console's
liveliness token (``alive/operator``) counts like the pilot's (``shared.failsafe.OperatorLoss``):
kill the console and the vehicle hovers, then lands.

Page protocol (server -> page): binary messages ``[kind u8][header length u32 LE][header JSON]
[image]`` with kind 1 = camera JPEG, 2 = the policy's view (PNG), newest only (a slow page skips
frames, never queues them); text messages ``{"t": "tick", ...}`` at 10 Hz with the state, the
decision, link ages, the hold reason, new events, new path points and the vehicles seen.
Page -> server: ``{"t": "select", "vehicle"}``, ``{"t": "control", "take": bool}``,
``{"t": "cmd", "kind": "takeoff|land|stop|emergency"}``, ``{"t": "rc", "lr", "fb", "ud", "yaw"}``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import struct
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import zenoh
from aiohttp import WSMsgType, web

from gcs.console.hub import Fleet, Image, VehicleFeed
from gcs.operator import OperatorLink
from shared.keys import Keyspace
from shared.messages import (
    RC_TTL_MAX_MS,
    EmergencyCmd,
    LandCmd,
    RcCmd,
    ReleaseCmd,
    StopCmd,
    TakeoffCmd,
)

log = logging.getLogger(__name__)

COOKIE = "mavnav_console"
KIND_CAMERA, KIND_VIEW = 1, 2
TICK_S = 0.1
#: How often a page's sender looks for a newer frame (s).
POLL_S = 0.01
#: The largest stick the keyboard may ask for (the page asks 40-60).
STICK_MAX = 100
LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass
class ConsoleConfig:
    bind: str = "127.0.0.1"
    port: int = 8470
    token: str = field(default_factory=lambda: secrets.token_urlsafe(18))
    #: The vehicle a new page shows first.
    vehicle: str = "mav0"
    prefix: str = "mav"
    #: At most this many camera frames per second to each page (newest only).
    fps: float = 15.0
    #: Keyboard rc ttl: the vehicle hovers this long after the last renewal (page closed, tab hidden).
    rc_ttl_ms: int = 300
    #: Host names this console answers to besides the bind address and loopback (e.g. its DNS name).
    hosts: tuple[str, ...] = ()
    tls: bool = False

    def url(self) -> str:
        host = "127.0.0.1" if self.bind in ("0.0.0.0", "::") else self.bind
        return f"{'https' if self.tls else 'http'}://{host}:{self.port}/?token={self.token}"


class Console:
    """The aiohttp application around a :class:`Fleet`."""

    def __init__(self, session: zenoh.Session, config: ConsoleConfig) -> None:
        self.session = session
        self.config = config
        self.fleet = Fleet(session, config.prefix)
        self._operators: dict[str, OperatorLink] = {}
        self._lock = threading.Lock()
        #: The page holding control, and of which vehicle.
        self.controller: web.WebSocketResponse | None = None
        self.controlled: str | None = None
        self.pages = 0
        self.operator(config.vehicle)  # our token from the start: a console up is an operator up
        self.app = web.Application(middlewares=[self._guard])
        self.app.router.add_get("/", self._index)
        self.app.router.add_get("/ws", self._ws)
        self.app.router.add_get("/static/{name}", self._static)
        self.app.router.add_get("/favicon.ico", self._no_icon)

    def operator(self, vehicle: str) -> OperatorLink:
        """The console's operator link to a vehicle, with its liveliness token (made on first use)."""
        with self._lock:
            op = self._operators.get(vehicle)
            if op is None:
                keys = Keyspace(vehicle=vehicle, prefix=self.config.prefix)
                op = self._operators[vehicle] = OperatorLink(self.session, keys, liveliness=True)
            return op

    # ------------------------------------------------------------ access

    def _hosts(self) -> set[str]:
        port = self.config.port
        names = {*LOOPBACK, self.config.bind, *self.config.hosts}
        return {f"{n}:{port}" for n in names} | {f"[{n}]:{port}" for n in names if ":" in n}

    def _origins(self) -> set[str]:
        scheme = "https" if self.config.tls else "http"
        return {f"{scheme}://{h}" for h in self._hosts()}

    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        if request.host not in self._hosts():
            return web.Response(status=403, text="forbidden: unknown Host\n")
        origin = request.headers.get("Origin")
        if origin is not None and origin not in self._origins():
            return web.Response(status=403, text="forbidden: foreign Origin\n")
        if request.path == "/ws" and origin is None:
            return web.Response(status=403, text="forbidden: a websocket needs an Origin\n")
        given = request.query.get("token") or request.cookies.get(COOKIE) or ""
        if not secrets.compare_digest(given.encode(), self.config.token.encode()):
            return web.Response(status=403, text="forbidden: wrong or missing token\n")
        resp: web.StreamResponse = await handler(request)
        if "token" in request.query and request.path == "/":
            resp.set_cookie(
                COOKIE, self.config.token, httponly=True, samesite="Strict", secure=self.config.tls
            )
        return resp

    # ------------------------------------------------------------ pages

    async def _no_icon(self, _request: web.Request) -> web.Response:
        return web.Response(status=204)

    async def _index(self, _request: web.Request) -> web.Response:
        html = resources.files("gcs.console").joinpath("static/index.html").read_text()
        return web.Response(text=html, content_type="text/html", headers={"Cache-Control": "no-store"})

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        types = {".js": "text/javascript", ".css": "text/css"}
        ext = name[name.rfind(".") :] if "." in name else ""
        if ext not in types or "/" in name or ".." in name:
            raise web.HTTPNotFound()
        f = resources.files("gcs.console").joinpath(f"static/{name}")
        if not f.is_file():
            raise web.HTTPNotFound()
        return web.Response(
            text=f.read_text(), content_type=types[ext], headers={"Cache-Control": "no-store"}
        )

    # ------------------------------------------------------------ the websocket

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=5.0, max_msg_size=4096)
        await ws.prepare(request)
        self.pages += 1
        page = {"vehicle": self.config.vehicle}
        sender = asyncio.create_task(self._push(ws, page))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    self._on_page(ws, page, json.loads(msg.data))
                except (ValueError, TypeError, KeyError) as e:
                    log.info("page message dropped: %s", e)
        finally:
            sender.cancel()
            self.pages -= 1
            self._page_gone(ws)
        return ws

    def _page_gone(self, ws: web.WebSocketResponse) -> None:
        if self.controller is not ws or self.controlled is None:
            return
        op = self.operator(self.controlled)
        if op.sticks != (0, 0, 0, 0):
            # Never leave the drone flying on a page's last sticks: zero them now (the ttl would
            # anyway, a moment later).
            op.send(RcCmd(ttl_ms=self.config.rc_ttl_ms))
        log.warning(
            "the page in control closed: %s stays latched until an operator releases it", self.controlled
        )
        self.controller = None

    def _on_page(self, ws: web.WebSocketResponse, page: dict[str, str], m: dict[str, Any]) -> None:
        t = m["t"]
        if t == "select":
            vid = str(m["vehicle"])
            Keyspace(vehicle=vid, prefix=self.config.prefix)  # raises ValueError on a bad id
            page["vehicle"] = vid
            return
        vid = page["vehicle"]
        in_control = self.controller is ws and self.controlled == vid
        if t == "control":
            if m["take"]:
                if self.controller is not None and self.controller is not ws and not self.controller.closed:
                    raise ValueError("another page holds control")
                self.controller, self.controlled = ws, vid
                self.operator(vid).send(StopCmd(ttl_ms=3000))
            elif in_control:
                self.operator(vid).send(ReleaseCmd(ttl_ms=3000))
                self.controller = self.controlled = None
            return
        if t == "cmd":
            kind = m["kind"]
            safety = {"stop": StopCmd, "emergency": EmergencyCmd}
            flying = {"takeoff": TakeoffCmd, "land": LandCmd}
            if kind in safety:
                self.operator(vid).send(safety[kind](ttl_ms=3000))
            elif kind in flying and in_control:
                self.operator(vid).send(flying[kind](ttl_ms=3000))
            else:
                raise ValueError(f"{kind}: not a command, or this page does not hold control")
            return
        if t == "rc" and in_control:
            sticks = [max(-STICK_MAX, min(STICK_MAX, int(m[k]))) for k in ("lr", "fb", "ud", "yaw")]
            ttl = min(self.config.rc_ttl_ms, RC_TTL_MAX_MS)
            self.operator(vid).send(
                RcCmd(lr=sticks[0], fb=sticks[1], ud=sticks[2], yaw=sticks[3], ttl_ms=ttl)
            )

    async def _push(self, ws: web.WebSocketResponse, page: dict[str, str]) -> None:
        """Newest camera and view at up to ``fps``, a tick at 10 Hz; a slow page skips frames."""
        sent = {KIND_CAMERA: 0, KIND_VIEW: 0}
        events_from = 0
        path_from = 0
        map_version = 0
        shown: str | None = None
        next_tick = 0.0
        # Frames go out at most ``fps`` a second each, newest only; the loop itself looks every
        # POLL_S, so a frame waits at most that long here (sleeping a whole frame period after
        # each send would skip every other frame of a 15 fps stream and add up to 67 ms).
        min_gap = 0.9 / max(self.config.fps, 0.1)
        last_sent = {KIND_CAMERA: 0.0, KIND_VIEW: 0.0}
        try:
            while not ws.closed:
                vid = page["vehicle"]
                feed = self.fleet.feed(vid)
                if vid != shown:
                    shown, events_from, path_from, map_version = vid, 0, 0, 0
                    sent = {KIND_CAMERA: 0, KIND_VIEW: 0}
                now = time.monotonic()
                for kind, img in ((KIND_CAMERA, feed.camera), (KIND_VIEW, feed.view)):
                    if img is not None and img.index != sent[kind] and now - last_sent[kind] >= min_gap:
                        sent[kind], last_sent[kind] = img.index, now
                        await ws.send_bytes(_frame(kind, img))
                if now >= next_tick:
                    next_tick = now + TICK_S
                    tick, events_from, path_from = self._tick(ws, feed, vid, events_from, path_from)
                    await ws.send_str(tick)
                    if feed.outline is not None and feed.outline_version != map_version:
                        map_version = feed.outline_version
                        await ws.send_str(json.dumps({"t": "map", **feed.outline}))
                await asyncio.sleep(POLL_S)
        except (ConnectionResetError, RuntimeError, asyncio.CancelledError):
            return

    def _tick(
        self, ws: web.WebSocketResponse, feed: VehicleFeed, vid: str, events_from: int, path_from: int
    ) -> tuple[str, int, int]:
        snap, path_end = feed.snapshot(path_from)
        events = feed.events_after(events_from)
        body = {
            "t": "tick",
            "vehicle": vid,
            "vehicles": self.fleet.vehicles(),
            "state": snap.state,
            "decision": snap.decision,
            "ages_s": snap.ages_s,
            "hold": snap.hold,
            "latched": snap.latched,
            "path": snap.path,
            "pose_source": snap.pose_source,
            "events": [e for _, e in events],
            "control": {
                "you": self.controller is ws and self.controlled == vid,
                "other": self.controller is not None and self.controller is not ws,
            },
            "server_ns": time.time_ns(),
        }
        return json.dumps(body), (events[-1][0] if events else events_from), path_end

    def close(self) -> None:
        self.fleet.close()
        for op in self._operators.values():
            op.close()


def _frame(kind: int, img: Image) -> bytes:
    header = json.dumps(
        {
            "w": img.width,
            "h": img.height,
            "seq": img.seq,
            "stamp_ns": img.stamp_ns,
            "arrival_ns": img.arrival_ns,
            "age_ms": (time.monotonic() - img.arrival_mono) * 1000.0,
        }
    ).encode()
    return struct.pack("<BI", kind, len(header)) + header + img.data
