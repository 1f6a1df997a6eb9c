"""The console's Zenoh side: what one vehicle publishes, newest first, for the web pages to read.

Every callback copies out and returns (nothing waits on a page); a page reads snapshots under a
lock. Images are relayed as the vehicle sent them (JPEG camera, PNG view), never decoded here,
but their dimensions are read from the image itself (JPEG SOF, PNG IHDR) and bounded first, so
no peer can hand a browser a 16000x16000 image. Malformed input is counted and dropped
(``shared.transport.safe_callback``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zenoh

from shared.camera import check_size, jpeg_size, png_size
from shared.keys import Keyspace, payload_limit
from shared.messages import (
    ArenaOutline,
    CameraHeader,
    Decision,
    DropCounter,
    Event,
    MessageError,
    State,
    decode,
    to_dict,
)
from shared.transport import Presence, safe_callback

log = logging.getLogger(__name__)

#: Events kept for a page that opens late.
EVENT_HISTORY = 200
#: Poses kept for the path trace (20 Hz state: about 8 minutes).
PATH_HISTORY = 10_000


@dataclass
class Image:
    """One relayed image: its bytes, its header, and when it arrived (this host's clocks)."""

    index: int
    data: bytes
    width: int
    height: int
    seq: int
    stamp_ns: int
    arrival_ns: int
    arrival_mono: float


@dataclass
class Snapshot:
    """What a page needs at one moment (everything JSON-ready but the images)."""

    state: dict[str, Any] | None
    decision: dict[str, Any] | None
    ages_s: dict[str, float | None]
    hold: str
    latched: bool
    path: list[tuple[float, float]] = field(default_factory=list)
    pose_source: str = ""


class VehicleFeed:
    """Subscriptions on one vehicle: camera, view, decision, state, every origin's events."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        self.keys = keys
        self.drops = DropCounter(f"console {keys.vehicle}", log)
        self._lock = threading.Lock()
        self.camera: Image | None = None
        self.view: Image | None = None
        self._index = 0
        self._state: State | None = None
        self._decision: Decision | None = None
        self._arrivals: dict[str, float] = {}
        self._events: deque[tuple[int, dict[str, Any]]] = deque(maxlen=EVENT_HISTORY)
        self._event_index = 0
        self._path: deque[tuple[float, float]] = deque(maxlen=PATH_HISTORY)
        self.hold = ""
        self.latched = False
        #: Where the path's points come from (the page labels the trace with it).
        self.pose_source = ""
        #: The simulator's arena outline (``sim/map``) and how many times it changed.
        self.outline: dict[str, Any] | None = None
        self.outline_version = 0
        s = session
        self._subs = [
            s.declare_subscriber(keys.camera(), safe_callback(self._on_camera, self.drops, "camera_")),
            s.declare_subscriber(keys.depth(), safe_callback(self._on_view, self.drops, "depth_")),
            s.declare_subscriber(keys.decision(), safe_callback(self._on_decision, self.drops, "decision_")),
            s.declare_subscriber(keys.state(), safe_callback(self._on_state, self.drops, "state_")),
            s.declare_subscriber(keys.event_any(), safe_callback(self._on_event, self.drops, "event_")),
            s.declare_subscriber(keys.heartbeat(), safe_callback(self._on_beat, self.drops, "heartbeat_")),
            s.declare_subscriber(keys.arena_map(), safe_callback(self._on_map, self.drops, "map_")),
        ]

    # ------------------------------------------------------------ Zenoh threads

    def _image(self, sample: zenoh.Sample, kind: str) -> Image | None:
        data = sample.payload.to_bytes()
        att = sample.attachment
        try:
            w, h = jpeg_size(data) if kind == "camera" else png_size(data)
            check_size(w, h, kind)
            seq = stamp = 0
            if kind == "camera" and att is not None:
                header = decode(att.to_bytes(), CameraHeader)
                seq, stamp = header.seq, header.stamp_ns
        except MessageError as e:
            self.drops.drop(f"{kind}_{e.kind}", e.reason)
            return None
        self._index += 1
        return Image(self._index, data, w, h, seq, stamp, time.time_ns(), time.monotonic())

    def _on_camera(self, sample: zenoh.Sample) -> None:
        img = self._image(sample, "camera")
        if img is not None:
            with self._lock:
                self.camera = img
                self._arrivals["camera"] = img.arrival_mono

    def _on_view(self, sample: zenoh.Sample) -> None:
        img = self._image(sample, "view")
        if img is not None:
            with self._lock:
                self.view = img
                self._arrivals["view"] = img.arrival_mono

    def _on_decision(self, sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), Decision)
        with self._lock:
            self._decision = d
            self._arrivals["decision"] = time.monotonic()

    def _on_state(self, sample: zenoh.Sample) -> None:
        st = decode(sample.payload.to_bytes(), State)
        with self._lock:
            self._state = st
            self._arrivals["state"] = time.monotonic()
            xy = self._xy(st)
            if xy is not None and st.flying:
                x, y = xy
                if not self._path or abs(self._path[-1][0] - x) + abs(self._path[-1][1] - y) > 0.02:
                    self._path.append((x, y))

    def _xy(self, st: State) -> tuple[float, float] | None:
        """The simulator's true pose, else the edge's dead-reckoned estimate (``est_x_m``)."""
        if st.pose_m is not None:
            self.pose_source = "simulator pose"
            return float(st.pose_m[0]), float(st.pose_m[1])
        ext = st.extra or {}
        if "est_x_m" in ext and "est_y_m" in ext:
            self.pose_source = "edge dead reckoning: an estimate"
            return float(ext["est_x_m"]), float(ext["est_y_m"])
        return None

    def _on_map(self, sample: zenoh.Sample) -> None:
        m = decode(sample.payload.to_bytes(), ArenaOutline, payload_limit(self.keys.arena_map()))
        d = {"arena": m.arena, "extent": m.extent, "boxes": m.boxes}
        with self._lock:
            if d != self.outline:
                self.outline = d
                self.outline_version += 1

    def _on_beat(self, _sample: zenoh.Sample) -> None:
        with self._lock:
            self._arrivals["heartbeat"] = time.monotonic()

    def _on_event(self, sample: zenoh.Sample) -> None:
        ev = decode(sample.payload.to_bytes(), Event)
        origin = self.keys.event_origin(str(sample.key_expr)) or ev.origin
        d = to_dict(ev)
        d["origin"] = origin  # the key is the word that counts, not the payload's
        with self._lock:
            self._event_index += 1
            self._events.append((self._event_index, d))
            if ev.code == "pilot_hold":
                self.hold = ev.text
            elif ev.code in ("pilot_resume", "pilot_exit"):
                self.hold = ""
            elif ev.code == "operator_latched" or (ev.code == "refused" and ev.cause == "latched"):
                self.latched = True
            elif ev.code == "operator_released":
                self.latched = False
            elif ev.code == "took_off" and origin in ("sim", "edge"):
                self._path.clear()

    # ------------------------------------------------------------ readers (pages)

    def events_after(self, index: int) -> list[tuple[int, dict[str, Any]]]:
        with self._lock:
            return [(i, e) for i, e in self._events if i > index]

    def snapshot(self, path_from: int = 0) -> tuple[Snapshot, int]:
        """The state of things now, and the path points from ``path_from`` on (and its new end)."""
        now = time.monotonic()
        with self._lock:
            ages: dict[str, float | None] = {
                k: (now - self._arrivals[k]) if k in self._arrivals else None
                for k in ("camera", "view", "state", "decision", "heartbeat")
            }
            path = list(self._path)
            start = min(path_from, len(path))
            snap = Snapshot(
                state=to_dict(self._state) if self._state is not None else None,
                decision=to_dict(self._decision) if self._decision is not None else None,
                ages_s=ages,
                hold=self.hold,
                latched=self.latched,
                path=path[start:],
                pose_source=self.pose_source,
            )
            return snap, len(path)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # best effort: the session closes anyway
                log.debug("undeclare failed", exc_info=True)


class Fleet:
    """Every vehicle seen on the keyspace (a ``sim`` or ``edge`` liveliness token), and a feed per
    vehicle a page has asked for (made on first use, kept)."""

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.session = session
        self.prefix = prefix
        self._presence = Presence(session, f"{prefix}/*/alive/*")
        self._feeds: dict[str, VehicleFeed] = {}
        self._lock = threading.Lock()

    def vehicles(self) -> list[dict[str, Any]]:
        """Vehicles alive now, with the roles seen on each (sim/edge, pilot, operator, gcs)."""
        seen: dict[str, set[str]] = {}
        for key in self._presence.alive():
            parts = key.split("/")
            if len(parts) == 4 and parts[2] == "alive":
                seen.setdefault(parts[1], set()).add(parts[3])
        return [{"id": v, "roles": sorted(r)} for v, r in sorted(seen.items()) if r & {"sim", "edge"}]

    def feed(self, vehicle: str) -> VehicleFeed:
        with self._lock:
            f = self._feeds.get(vehicle)
            if f is None:
                f = self._feeds[vehicle] = VehicleFeed(
                    self.session, Keyspace(vehicle=vehicle, prefix=self.prefix)
                )
            return f

    def close(self) -> None:
        with self._lock:
            for f in self._feeds.values():
                f.close()
            self._feeds.clear()
        self._presence.close()
