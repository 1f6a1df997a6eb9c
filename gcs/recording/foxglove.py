"""Foxglove views of a recording: schema'd topics derived from the raw samples as they are written.

Why derived topics beside the raw ones, not schemas on the raw channels: a raw channel must hold
each sample byte for byte (``gcs replay`` republishes it), and none of them is a Foxglove message:
the camera is a bare JPEG with its header in the attachment, the pose is two fields of a state,
and a JSON channel holds whatever a sender put on the key, malformed messages included, so no
schema would be true of every message on it. A derived topic holds only what decoded and
validated (``shared.messages.decode``), re-encoded for Foxglove, so its schema holds for every
message; what does not decode is counted (``foxglove_<kind>``) and gets no derived message. The
cost is the camera stored twice (zstd cannot shrink a JPEG): ``gcs record --no-foxglove`` writes
the raw channels alone.

Derived topics (``<key>/@<view>``: a chunk that starts with ``@`` is no Zenoh key of ours, so no
derived topic can collide with a recorded key; channel metadata ``{"derived_from": <key>}``, which
:func:`gcs.recording.read_recording` and so ``gcs replay`` skip):

- ``camera/@image``: ``foxglove.CompressedImage`` (format ``jpeg``), the frame's bytes unchanged,
  timestamp = the header's ``stamp_ns``, frame id ``camera``;
- ``depth/@image``: the pilot's 128x128 view (format ``png``), timestamp = the stamp of the camera
  frame it was computed from (its ``frame_seq``), else the sender's publish time, frame id
  ``camera``;
- ``state/@pose`` and ``state/@tf`` (and the same for ``sim/truth``): ``foxglove.PoseInFrame``
  (frame ``world``) and ``foxglove.FrameTransform`` ``world`` -> ``base_link`` from ``pose_m`` and
  ``yaw_deg``, for samples that carry a pose (the simulator's; the drone's state has none);
- ``sim/map/@scene``: the simulator's arena outline (``ArenaOutline``) as a ``foxglove.SceneUpdate``
  in frame ``world``: each obstacle's footprint as a flat box on the floor (the outline gives no
  heights), so the 3D panel draws the vehicle among the walls. Its JSON has no ``@json`` topic:
  its list of rectangles (arrays of arrays) is outside what Foxglove's panels read;
- ``decision/@probs``: the 7x7 action probabilities as a ``foxglove.CompressedImage`` (PNG, 16
  pixels a cell, viridis scaled to the largest probability, the chosen action outlined; row 0 =
  climb at the top, column 0 = left), frame id ``action_grid``;
- ``<key>/@json`` for state, ``cmd/<source>``, ``event/<role>``, decision, heartbeat and
  ``sim/truth``: the message as JSON (message encoding ``json``) with a JSON Schema (schema
  encoding ``jsonschema``, names ``mavnav.State``, ``mavnav.Command``, ...), both derived from the
  msgspec types of ``shared.messages`` (:func:`json_schema`). Fields that are None are left out
  rather than written as null, which keeps the schemas in the subset Foxglove's panels read.

Foxglove's schemas and their protobuf encoding come from the ``foxglove-sdk`` package
(``foxglove.messages``); nothing here restates them.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec

from shared.keys import ATTACHMENT_LIMIT, Keyspace, payload_limit
from shared.messages import (
    AnyCommand,
    ArenaOutline,
    CameraHeader,
    Decision,
    DropCounter,
    Event,
    Heartbeat,
    Message,
    MessageError,
    State,
    Truth,
    ViewHeader,
    decode,
    decode_command,
    decode_heartbeat,
    to_dict,
)

log = logging.getLogger(__name__)

#: Frames of the 3D panel.
WORLD_FRAME = "world"
BODY_FRAME = "base_link"
CAMERA_FRAME = "camera"
GRID_FRAME = "action_grid"
#: Pixels a side of one action cell in the decision image.
CELL_PX = 16
#: Height of an obstacle's footprint in the 3D panel (m) and its colour (RGBA, 0..1).
FOOTPRINT_M = 0.05
FOOTPRINT_RGBA = (0.55, 0.55, 0.6, 0.9)
#: Camera stamps kept for the pilot's view (its attachment names a frame by seq, not a time).
FRAME_STAMPS = 512

_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class SchemaDef:
    """A schema of the file and the message encoding its channels use."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


@dataclass(frozen=True)
class Derived:
    """One derived message: its topic, its schema, its bytes."""

    topic: str
    schema: SchemaDef
    data: bytes


# ---------------------------------------------------------------- JSON Schemas from the msgspec types


def _inline(node: Any, defs: dict[str, Any], depth: int = 0) -> Any:
    """``node`` with every ``$ref`` replaced by its definition (our types are not recursive)."""
    if depth > 32:
        raise ValueError("JSON Schema nests too deep (a recursive type?)")
    if isinstance(node, list):
        return [_inline(n, defs, depth + 1) for n in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        target = defs[str(node["$ref"]).rsplit("/", 1)[-1]]
        node = {**target, **{k: v for k, v in node.items() if k != "$ref"}}
    return {k: _inline(v, defs, depth + 1) for k, v in node.items() if k not in ("$defs", "discriminator")}


def _for_foxglove(node: Any) -> Any:
    """Fit the schema to the derived JSON and to what Foxglove's panels read, without loosening it.

    - ``anyOf [X, null]`` -> X: the derived JSON leaves None out (the field is optional: it has a
      default, so it is not required), so null never occurs;
    - an ``enum`` of strings (a ``Literal``) also says ``"type": "string"``: Foxglove reads a field's
      type from ``type``;
    - an object without ``properties`` (a ``dict[str, float]``) gets an empty one, which says nothing
      more but is what Foxglove expects of every object.
    """
    if isinstance(node, list):
        return [_for_foxglove(n) for n in node]
    if not isinstance(node, dict):
        return node
    out = {k: _for_foxglove(v) for k, v in node.items()}
    alts = out.get("anyOf")
    if isinstance(alts, list):
        kept = [a for a in alts if a != {"type": "null"}]
        if len(kept) < len(alts):
            del out["anyOf"]
            if out.get("default", 0) is None:
                del out["default"]
            if len(kept) == 1:
                out = {**kept[0], **out}
            else:
                out["anyOf"] = kept
    enum = out.get("enum")
    if isinstance(enum, list) and "type" not in out and enum and all(isinstance(v, str) for v in enum):
        out["type"] = "string"
    if out.get("type") == "object" and "properties" not in out:
        out["properties"] = {}
    return out


def _merge_variants(variants: list[dict[str, Any]]) -> dict[str, Any]:
    """One object schema for a tagged union, which Foxglove needs at the top: each property as the
    variants agree on it (their types only where they differ), the variants themselves kept in
    ``anyOf`` so that a validator still checks each message against its own kind's bounds."""
    seen: dict[str, list[dict[str, Any]]] = {}
    for v in variants:
        for name, prop in v.get("properties", {}).items():
            seen.setdefault(name, []).append(prop)
    props: dict[str, Any] = {}
    for name, alts in seen.items():
        if all(a == alts[0] for a in alts):
            props[name] = alts[0]
        elif all(isinstance(a.get("enum"), list) for a in alts):
            values = sorted({str(x) for a in alts for x in a["enum"]})
            props[name] = {"type": "string", "enum": values}
        else:
            types = {a.get("type") for a in alts}
            props[name] = {"type": types.pop()} if len(types) == 1 and None not in types else {}
    required = set.intersection(*(set(v.get("required", [])) for v in variants)) if variants else set()
    out: dict[str, Any] = {"type": "object", "properties": props, "anyOf": variants}
    if required:
        out["required"] = sorted(required)
    return out


def json_schema(type_: Any, name: str) -> dict[str, Any]:
    """The JSON Schema of a message type of ``shared.messages`` (or a union of them), as derived
    by ``msgspec.json.schema`` and fitted to the derived JSON (see :func:`_for_foxglove`)."""
    raw = msgspec.json.schema(type_)
    root = _for_foxglove(_inline(raw, raw.get("$defs", {})))
    if root.get("type") != "object" and isinstance(root.get("anyOf"), list):
        root = _merge_variants(root["anyOf"])
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **root, "title": name}


def derived_json(msg: Message) -> bytes:
    """A validated message as the JSON of its derived topic: like ``shared.messages.encode``, but
    without the fields that are None (see :func:`_for_foxglove`)."""
    return msgspec.json.encode({k: v for k, v in to_dict(msg).items() if v is not None})


@functools.cache
def _json_schema_def(name: str, type_: Any) -> SchemaDef:
    data = msgspec.json.encode(json_schema(type_, name))
    return SchemaDef(name, "jsonschema", data, "json")


@functools.cache
def _foxglove_schema_def(type_name: str) -> SchemaDef:
    """A well-known Foxglove schema, as the SDK ships it (a protobuf FileDescriptorSet)."""
    import foxglove.messages as fm

    schema = getattr(fm, type_name).get_schema()
    return SchemaDef(schema.name, schema.encoding, bytes(schema.data), schema.encoding)


@functools.lru_cache(maxsize=1024)
def _keyspace_of(key: str) -> Keyspace | None:
    return Keyspace.of(key)


def _stamp(ns: int) -> Any:
    from foxglove.messages import Timestamp

    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def _image_format(data: bytes) -> str | None:
    if data.startswith(_JPEG_MAGIC):
        return "jpeg"
    if data.startswith(_PNG_MAGIC):
        return "png"
    return None


_JsonDecoder = Callable[[bytes, str], Message]


def _state(data: bytes, key: str) -> Message:
    return decode(data, State, payload_limit(key))


def _truth(data: bytes, key: str) -> Message:
    return decode(data, Truth, payload_limit(key))


def _event(data: bytes, key: str) -> Message:
    return decode(data, Event, payload_limit(key))


def _decision(data: bytes, key: str) -> Message:
    return decode(data, Decision, payload_limit(key))


def _command(data: bytes, key: str) -> Message:
    return decode_command(data)


def _heartbeat(data: bytes, key: str) -> Message:
    return decode_heartbeat(data)


#: The JSON keys by kind: schema name, message type (for the schema), decoder (key: for its limit).
JSON_TYPES: dict[str, tuple[str, Any, _JsonDecoder]] = {
    "state": ("mavnav.State", State, _state),
    "truth": ("mavnav.Truth", Truth, _truth),
    "event": ("mavnav.Event", Event, _event),
    "decision": ("mavnav.Decision", Decision, _decision),
    "cmd": ("mavnav.Command", AnyCommand, _command),
    "heartbeat": ("mavnav.Heartbeat", Heartbeat, _heartbeat),
}


def _kind_of(key: str) -> str | None:
    """Which of our keys ``key`` is (``camera``, ``state``, ``cmd``, ...), via its Keyspace."""
    ks = _keyspace_of(key)
    if ks is None:
        return None
    if key == ks.camera():
        return "camera"
    if key == ks.depth():
        return "depth"
    if key == ks.state():
        return "state"
    if key == ks.truth_pose():
        return "truth"
    if key == ks.arena_map():
        return "map"
    if key == ks.decision():
        return "decision"
    if key == ks.heartbeat():
        return "heartbeat"
    if ks.cmd_source(key) is not None:
        return "cmd"
    if ks.event_origin(key) is not None:
        return "event"
    return None


class FoxgloveViews:
    """Turns each recorded sample into its derived Foxglove messages (see the module docstring).

    Never raises for what a sender put on the wire: a sample that does not decode is counted in
    ``drops`` (kinds ``foxglove_<what>_<reason>``) and derives nothing.
    """

    def __init__(self, drops: DropCounter | None = None) -> None:
        self.drops = drops if drops is not None else DropCounter("foxglove views", log)
        #: camera header seq -> stamp_ns, newest last (for the pilot's view).
        self._frame_stamps: OrderedDict[int, int] = OrderedDict()
        self.count = 0

    def derive(
        self, key: str, payload: bytes, attachment: bytes | None, publish_time_ns: int
    ) -> list[Derived]:
        kind = _kind_of(key)
        if kind is None:
            return []
        try:
            out = self._derive(kind, key, payload, attachment, publish_time_ns)
        except MessageError as e:
            self.drops.drop(f"foxglove_{kind}_{e.kind}", f"{key}: {e.reason}")
            return []
        except Exception as e:  # a bug here must cost a derived message, never the recording
            self.drops.drop(f"foxglove_{kind}_error", f"{key}: {type(e).__name__}: {e}")
            log.debug("deriving from %s failed", key, exc_info=True)
            return []
        self.count += len(out)
        return out

    def _derive(
        self, kind: str, key: str, payload: bytes, attachment: bytes | None, publish_time_ns: int
    ) -> list[Derived]:
        if kind == "camera":
            return self._camera(key, payload, attachment, publish_time_ns)
        if kind == "depth":
            return self._view(key, payload, attachment, publish_time_ns)
        if kind == "map":
            outline = decode(payload, ArenaOutline, payload_limit(key))
            return [self._scene(key, outline, outline.stamp_ns or publish_time_ns)]
        name, type_, decoder = JSON_TYPES[kind]
        msg = decoder(payload, key)
        out = [Derived(f"{key}/@json", _json_schema_def(name, type_), derived_json(msg))]
        stamp = msg.stamp_ns or publish_time_ns
        pose = msg.pose_m if isinstance(msg, State | Truth) else None
        if isinstance(msg, State | Truth) and pose is not None:
            out += self._pose(key, pose, msg.yaw_deg, stamp)
        elif isinstance(msg, Decision):
            image = self._probs_image(msg)
            if image is not None:
                out.append(self._image(f"{key}/@probs", image, "png", stamp, GRID_FRAME))
        return out

    def _image(self, topic: str, data: bytes, fmt: str, stamp_ns: int, frame: str) -> Derived:
        from foxglove.messages import CompressedImage

        msg = CompressedImage(timestamp=_stamp(stamp_ns), frame_id=frame, data=data, format=fmt)
        return Derived(topic, _foxglove_schema_def("CompressedImage"), msg.encode())

    def _camera(self, key: str, payload: bytes, attachment: bytes | None, publish_ns: int) -> list[Derived]:
        if attachment is None:
            raise MessageError("no_header", "a camera frame without its header")
        header = decode(attachment, CameraHeader, ATTACHMENT_LIMIT)
        fmt = _image_format(payload)
        if fmt is None:
            raise MessageError("not_an_image", f"{len(payload)} bytes that are neither JPEG nor PNG")
        stamp = header.stamp_ns or publish_ns
        self._frame_stamps[header.seq] = stamp
        self._frame_stamps.move_to_end(header.seq)
        while len(self._frame_stamps) > FRAME_STAMPS:
            self._frame_stamps.popitem(last=False)
        return [self._image(f"{key}/@image", payload, fmt, stamp, CAMERA_FRAME)]

    def _view(self, key: str, payload: bytes, attachment: bytes | None, publish_ns: int) -> list[Derived]:
        fmt = _image_format(payload)
        if fmt is None:
            raise MessageError("not_an_image", f"{len(payload)} bytes that are neither PNG nor JPEG")
        stamp = publish_ns
        if attachment is not None:
            header = decode(attachment, ViewHeader, ATTACHMENT_LIMIT)
            # The view shows a camera frame: at that frame's time, it lines up with the image.
            stamp = self._frame_stamps.get(header.frame_seq, publish_ns)
        return [self._image(f"{key}/@image", payload, fmt, stamp, CAMERA_FRAME)]

    def _pose(self, key: str, pose_m: list[float], yaw_deg: float, stamp_ns: int) -> list[Derived]:
        from foxglove.messages import FrameTransform, Pose, PoseInFrame, Quaternion, Vector3

        x, y, z = (float(c) for c in pose_m)
        if not all(math.isfinite(c) for c in (x, y, z, yaw_deg)):
            raise MessageError("not_finite", f"pose {pose_m} yaw {yaw_deg}")
        # yaw_deg is clockwise seen from above (z up); a rotation about +z is counter-clockwise.
        half = math.radians(-float(yaw_deg)) / 2.0
        t = _stamp(stamp_ns)
        position = Vector3(x=x, y=y, z=z)
        rotation = Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
        pose = PoseInFrame(
            timestamp=t, frame_id=WORLD_FRAME, pose=Pose(position=position, orientation=rotation)
        )
        tf = FrameTransform(
            timestamp=t,
            parent_frame_id=WORLD_FRAME,
            child_frame_id=BODY_FRAME,
            translation=position,
            rotation=rotation,
        )
        return [
            Derived(f"{key}/@pose", _foxglove_schema_def("PoseInFrame"), pose.encode()),
            Derived(f"{key}/@tf", _foxglove_schema_def("FrameTransform"), tf.encode()),
        ]

    def _scene(self, key: str, outline: ArenaOutline, stamp_ns: int) -> Derived:
        from foxglove.messages import (
            Color,
            CubePrimitive,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            Vector3,
        )

        r, g, b, a = FOOTPRINT_RGBA
        cubes = []
        for x0, y0, x1, y1 in outline.boxes:
            if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
                raise MessageError("not_finite", f"box {[x0, y0, x1, y1]}")
            centre = Vector3(x=(x0 + x1) / 2.0, y=(y0 + y1) / 2.0, z=FOOTPRINT_M / 2.0)
            cubes.append(
                CubePrimitive(
                    pose=Pose(position=centre, orientation=Quaternion(w=1.0)),
                    size=Vector3(x=abs(x1 - x0), y=abs(y1 - y0), z=FOOTPRINT_M),
                    color=Color(r=r, g=g, b=b, a=a),
                )
            )
        # One entity, replaced by each outline (same id): the panel shows the newest.
        entity = SceneEntity(timestamp=_stamp(stamp_ns), frame_id=WORLD_FRAME, id="arena", cubes=cubes)
        update = SceneUpdate(entities=[entity])
        return Derived(f"{key}/@scene", _foxglove_schema_def("SceneUpdate"), update.encode())

    @staticmethod
    def _probs_image(msg: Decision) -> bytes | None:
        """The action probabilities as a PNG heat map, or None when they are not a square grid."""
        import cv2
        import numpy as np

        n = len(msg.probs)
        side = math.isqrt(n)
        if n == 0 or side * side != n or msg.action >= n:
            return None
        p = np.asarray(msg.probs, dtype=np.float64).reshape(side, side)
        if not np.isfinite(p).all():
            return None
        top = float(p.max())
        scaled = np.zeros_like(p) if top <= 0 else np.clip(p / top, 0.0, 1.0)
        cells = np.round(scaled * 255).astype(np.uint8)
        img = cv2.applyColorMap(np.kron(cells, np.ones((CELL_PX, CELL_PX), np.uint8)), cv2.COLORMAP_VIRIDIS)
        r, c = divmod(int(msg.action), side)
        corner = (c * CELL_PX, r * CELL_PX)
        far = ((c + 1) * CELL_PX - 1, (r + 1) * CELL_PX - 1)
        cv2.rectangle(img, corner, far, (255, 255, 255), 2)
        ok, buf = cv2.imencode(".png", img)
        return bytes(buf.tobytes()) if ok else None
