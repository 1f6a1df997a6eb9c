"""Recordings that Foxglove shows: derived, schema'd topics beside the raw samples (``gcs record``).

The Foxglove messages are decoded here with plain ``google.protobuf`` from the schema that the
file carries (not with the SDK that wrote them), and the JSON against its JSON Schema with the
``jsonschema`` validator when it is installed.
"""

from __future__ import annotations

import json
import math
import signal
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh

from gcs.recording import Recorder, read_recording, recording_info
from gcs.recording.foxglove import JSON_TYPES, derived_json, json_schema
from shared.keys import Keyspace
from shared.messages import (
    CameraHeader,
    Decision,
    DropCounter,
    Event,
    Heartbeat,
    MoveCmd,
    RcCmd,
    State,
    TakeoffCmd,
    Truth,
    encode,
)
from shared.transport import wait_until
from tests.conftest import Procs, zenoh_flags

FOXGLOVE_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def _proto_class(schema: Any) -> Any:
    """A message class for a protobuf schema record (a FileDescriptorSet), via google.protobuf."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert schema.encoding == "protobuf"
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _read_all(path: Path) -> list[tuple[Any, Any, Any]]:
    """Every (schema, channel, message) of a file, with the ``mcap`` package's own reader."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages())


def _validator(schema: dict[str, Any]) -> Any:
    """A JSON Schema validator (the schema checked first), or None without ``jsonschema``
    (a dev dependency): the rest of each test runs all the same."""
    try:
        import jsonschema
    except ImportError:
        return None
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def _errors(validator: Any, doc: Any) -> list[str]:
    return [] if validator is None else [e.message for e in validator.iter_errors(doc)]


def _readable_by_foxglove(node: dict[str, Any], path: str) -> None:
    """What Foxglove's panels need of a JSON Schema: every property an object, array or scalar
    named by one ``type``, every object with ``properties``, every array with typed items."""
    assert node.get("type") == "object" and isinstance(node.get("properties"), dict), path
    for name, prop in node["properties"].items():
        where = f"{path}.{name}"
        assert prop.get("type") in FOXGLOVE_TYPES, (where, prop)
        if prop["type"] == "object":
            _readable_by_foxglove(prop, where)
        elif prop["type"] == "array":
            assert prop["items"].get("type") in FOXGLOVE_TYPES, (where, prop)


def _imdecode(data: bytes, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    assert img is not None, "not an image"
    return img


def _rotate(q: Any, v: tuple[float, float, float]) -> np.ndarray:
    """``v`` rotated by the unit quaternion ``q`` (x, y, z, w)."""
    u = np.array([q.x, q.y, q.z])
    vv = np.array(v, dtype=float)
    return vv + 2.0 * np.cross(u, np.cross(u, vv) + q.w * vv)


def test_json_schemas_come_from_the_message_types_and_hold_for_the_derived_json() -> None:
    state = State(
        seq=3, stamp_ns=5, flying=True, battery_pct=80, height_cm=90, yaw_deg=10, pitch_deg=0,
        roll_deg=0, vel_cm_s=[1, 2, 3], tof_cm=90, extra={"temp": 40.0},
    )  # fmt: skip
    samples: dict[str, list[Any]] = {
        "state": [state],
        "truth": [Truth(pose_m=[1, 2, 3], yaw_deg=4, flying=True, collisions=0)],
        "event": [Event(code="refused", cause="stale", cmd_source="pilot", cmd_seq=4, cmd_kind="rc")],
        "decision": [Decision(action=24, probs=[1 / 49] * 49, latency_ms={"total": 3.0})],
        "cmd": [RcCmd(lr=10), MoveCmd(op="cw", deg=30), TakeoffCmd(session="abc")],
        "heartbeat": [Heartbeat(seq=1)],
    }
    for kind, (name, type_, _) in JSON_TYPES.items():
        schema = json_schema(type_, name)
        assert schema["title"] == name
        _readable_by_foxglove(schema, name)
        v = _validator(schema)
        for msg in samples[kind]:
            doc = json.loads(derived_json(msg))
            assert None not in doc.values()  # None is left out, never written as null
            errors = _errors(v, doc)
            assert not errors, (name, doc, errors)
    # The union keeps each kind's own bounds: an rc with a 5 s dead-man time is no command.
    cmd = _validator(json_schema(JSON_TYPES["cmd"][1], "mavnav.Command"))
    if cmd is not None:
        assert _errors(cmd, {"kind": "rc", "ttl_ms": 5000}) and not _errors(
            cmd, {"kind": "land", "ttl_ms": 5000}
        )
    # Each kind of the union is described from its own type, not written here.
    assert {"rc", "move", "go", "takeoff", "land", "stop", "emergency", "release"} == set(
        json_schema(JSON_TYPES["cmd"][1], "c")["properties"]["kind"]["enum"]
    )


def test_malformed_samples_are_recorded_but_get_no_view_and_old_layout_reads_the_same(
    tmp_path: Path,
) -> None:
    keys = Keyspace()
    jpeg = cv2.imencode(".jpg", np.full((24, 32, 3), 90, np.uint8))[1].tobytes()
    head = encode(CameraHeader(seq=1, stamp_ns=1_700_000_000_123_456_789, width=32, height=24))
    state = State(
        seq=1, stamp_ns=7, flying=True, battery_pct=80, height_cm=90, yaw_deg=90, pitch_deg=0,
        roll_deg=0, vel_cm_s=[0, 0, 0], tof_cm=90, pose_m=[1.0, 2.0, 1.5],
    )  # fmt: skip
    samples: list[tuple[str, bytes, str, bytes | None]] = [
        (keys.camera(), jpeg, "image/jpeg", head),
        (keys.camera(), b"not a jpeg", "image/jpeg", head),
        (keys.camera(), jpeg, "image/jpeg", b"{not json"),
        (keys.state(), encode(state), "application/json", None),
        (keys.state(), b'{"v": 1, "seq": 2}', "application/json", None),
        (keys.event("sim"), b"\xff", "application/json", None),
        (
            keys.decision(),
            encode(Decision(action=60, probs=[0.5, 0.5], latency_ms={})),
            "application/json",
            None,
        ),
        (f"{keys.base}/cmd", b'{"kind": "takeoff"}', "application/json", None),  # version 1: not ours
    ]
    drops = DropCounter("test")
    files = {True: tmp_path / "views.mcap", False: tmp_path / "raw.mcap"}
    for foxglove, path in files.items():
        with Recorder(path, foxglove=foxglove, drops=drops) as rec:
            for s in samples:
                rec.add(*s)
    for path in files.values():
        got = [(r.key, r.payload, r.encoding, r.attachment) for r in read_recording(path)]
        assert got == samples, path
    assert recording_info(files[False])["derived"] == {}
    derived = recording_info(files[True])["derived"]
    # One good frame, one state with its pose, the decision's JSON (no square grid: no image).
    assert derived == {
        f"{keys.camera()}/@image": 1,
        f"{keys.state()}/@json": 1,
        f"{keys.state()}/@pose": 1,
        f"{keys.state()}/@tf": 1,
        f"{keys.decision()}/@json": 1,
    }
    assert drops.counts == {
        "foxglove_camera_not_an_image": 1,
        "foxglove_camera_malformed": 1,
        "foxglove_state_missing_field": 1,
        "foxglove_event_malformed": 1,
    }
    by_topic = {ch.topic: (sch, msg) for sch, ch, msg in _read_all(files[True])}
    sch, msg = by_topic[f"{keys.camera()}/@image"]
    img = _proto_class(sch).FromString(msg.data)
    assert (img.format, img.frame_id, img.data) == ("jpeg", "camera", jpeg)
    assert (img.timestamp.seconds, img.timestamp.nanos) == (1_700_000_000, 123_456_789)
    # yaw 90 is clockwise seen from above: the nose, +x of base_link, points to world -y.
    sch, msg = by_topic[f"{keys.state()}/@tf"]
    tf = _proto_class(sch).FromString(msg.data)
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
    assert (tf.translation.x, tf.translation.y, tf.translation.z) == (1.0, 2.0, 1.5)
    assert np.allclose(_rotate(tf.rotation, (1.0, 0.0, 0.0)), (0.0, -1.0, 0.0), atol=1e-9)


def test_a_recorded_flight_opens_in_foxglove_and_replays_byte_for_byte(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    """The simulator flown by the pilot (``gcs fly``, sim-truth depth), recorded by ``gcs record``."""
    keys = Keyspace(vehicle="fox")
    out = tmp_path / "flight.mcap"
    z = [*zenoh_flags(zenoh_endpoint, listen=False), "--vehicle", keys.vehicle]
    # Every frame the simulator published, as it arrived here: (payload, attachment) by seq.
    frames: dict[int, tuple[bytes, bytes]] = {}
    lock = threading.Lock()

    def on_frame(s: zenoh.Sample) -> None:
        att = s.attachment
        assert att is not None
        with lock:
            frames[json.loads(att.to_bytes())["seq"]] = (s.payload.to_bytes(), att.to_bytes())

    sub = hub.declare_subscriber(keys.camera(), on_frame)
    rec = procs.start(
        "-m", "gcs", "record", "--out", str(out), "--flush-s", "0.2", "--no-progress", *z, name="record"
    )  # fmt: skip
    sim = procs.start("-m", "sim", "--arena", "hallway", "--publish-depth", *z, name="sim")
    # The recorder sees the simulator before the pilot starts, so the flight is recorded whole.
    assert wait_until(
        lambda: out.is_file() and any(r.key == keys.state() for r in read_recording(out)), 60, 0.2
    ), Procs.output(rec) + Procs.output(sim)
    pilot = procs.start(
        "-m", "gcs", "fly", "--depth", "sim-truth", "--takeoff", "--duration", "4", *z, name="pilot"
    )  # fmt: skip
    assert Procs.wait_exit(pilot, 180) == 0, Procs.output(pilot)[-3000:]
    rec.send_signal(signal.SIGINT)
    assert Procs.wait_exit(rec, 30) == 0, Procs.output(rec)
    sim.send_signal(signal.SIGTERM)
    assert Procs.wait_exit(sim, 30) == 0, Procs.output(sim)
    sub.undeclare()
    assert "without a Foxglove view" not in Procs.output(rec), Procs.output(rec)

    # Every publisher set its encoding: the raw samples say what they are.
    raw = list(read_recording(out))
    encodings = {r.key: r.encoding for r in raw}
    assert encodings[keys.camera()] == "image/jpeg" and encodings[keys.depth()] == "image/png"
    assert encodings[keys.truth_depth()] == "application/octet-stream"
    for key in (keys.state(), keys.decision(), keys.heartbeat(), keys.cmd("pilot"), keys.event("sim"),
                keys.event("pilot"), keys.arena_map()):  # fmt: skip
        assert encodings[key] == "application/json", (key, encodings)

    # The channels: raw samples without schemas, the derived ones with Foxglove's or ours.
    everything = _read_all(out)
    schema_of = {ch.topic: (sch.name if sch else None, ch.message_encoding) for sch, ch, _ in everything}
    expected = {
        f"{keys.camera()}/@image": ("foxglove.CompressedImage", "protobuf"),
        f"{keys.depth()}/@image": ("foxglove.CompressedImage", "protobuf"),
        f"{keys.decision()}/@probs": ("foxglove.CompressedImage", "protobuf"),
        f"{keys.state()}/@pose": ("foxglove.PoseInFrame", "protobuf"),
        f"{keys.state()}/@tf": ("foxglove.FrameTransform", "protobuf"),
        f"{keys.arena_map()}/@scene": ("foxglove.SceneUpdate", "protobuf"),
        f"{keys.state()}/@json": ("mavnav.State", "json"),
        f"{keys.decision()}/@json": ("mavnav.Decision", "json"),
        f"{keys.heartbeat()}/@json": ("mavnav.Heartbeat", "json"),
        f"{keys.cmd('pilot')}/@json": ("mavnav.Command", "json"),
        f"{keys.event('sim')}/@json": ("mavnav.Event", "json"),
        f"{keys.event('pilot')}/@json": ("mavnav.Event", "json"),
    }
    for topic, schema in expected.items():
        assert schema_of.get(topic) == schema, (topic, schema_of.get(topic))
    assert schema_of[keys.camera()] == (None, "image/jpeg")
    derived = [(sch, ch, m) for sch, ch, m in everything if "derived_from" in ch.metadata]
    assert {ch.topic for _, ch, _ in derived} == set(expected)

    # Each camera image is the frame the simulator published, bytes and pixels, at its stamp.
    classes = {sch.name: _proto_class(sch) for sch, _, _ in derived if sch.encoding == "protobuf"}
    images = [
        classes["foxglove.CompressedImage"].FromString(m.data)
        for _, ch, m in derived
        if ch.topic == f"{keys.camera()}/@image"
    ]
    assert len(images) >= 20
    n_cam = sum(r.key == keys.camera() for r in raw)
    assert len(images) == n_cam
    for img in images[:: max(1, len(images) // 10)]:
        stamp = img.timestamp.seconds * 1_000_000_000 + img.timestamp.nanos
        match = [(p, a) for p, a in frames.values() if json.loads(a)["stamp_ns"] == stamp]
        assert (
            len(match) == 1 and img.data == match[0][0] and (img.format, img.frame_id) == ("jpeg", "camera")
        )
        shown = _imdecode(img.data)
        sent = _imdecode(match[0][0])
        header = json.loads(match[0][1])
        assert shown.shape == (header["height"], header["width"], 3) and np.array_equal(shown, sent)
    # The pilot's view: its 128x128 PNG, stamped like the camera frame it was computed from.
    views = [classes["foxglove.CompressedImage"].FromString(m.data) for _, ch, m in derived
             if ch.topic == f"{keys.depth()}/@image"]  # fmt: skip
    assert views and all(v.format == "png" for v in views)
    frame_stamps = {json.loads(a)["stamp_ns"] for _, a in frames.values()}
    stamped = sum(v.timestamp.seconds * 1_000_000_000 + v.timestamp.nanos in frame_stamps for v in views)
    assert stamped >= 0.9 * len(views), (stamped, len(views))
    view = _imdecode(views[-1].data, cv2.IMREAD_UNCHANGED)
    assert view.shape == (128, 128) and view.dtype == np.uint8
    grid = [classes["foxglove.CompressedImage"].FromString(m.data) for _, ch, m in derived
            if ch.topic == f"{keys.decision()}/@probs"]  # fmt: skip
    heat = _imdecode(grid[-1].data)
    assert heat.shape == (7 * 16, 7 * 16, 3)

    # The arena: each obstacle rectangle of the outline as a footprint on the floor of the 3D panel.
    outline = json.loads(next(r.payload for r in raw if r.key == keys.arena_map()))
    scene = next(
        classes["foxglove.SceneUpdate"].FromString(m.data)
        for _, ch, m in derived
        if ch.topic == f"{keys.arena_map()}/@scene"
    )
    (entity,) = scene.entities
    assert entity.frame_id == "world" and len(entity.cubes) == len(outline["boxes"]) > 10
    for cube, (x0, y0, x1, y1) in zip(entity.cubes, outline["boxes"], strict=True):
        assert math.isclose(cube.pose.position.x, (x0 + x1) / 2) and math.isclose(cube.size.y, y1 - y0)

    # The pose: each state's pose_m and yaw, as the 3D panel's world -> base_link.
    states = [json.loads(r.payload) for r in raw if r.key == keys.state()]
    tfs = [classes["foxglove.FrameTransform"].FromString(m.data) for _, ch, m in derived
           if ch.topic == f"{keys.state()}/@tf"]  # fmt: skip
    poses = [classes["foxglove.PoseInFrame"].FromString(m.data) for _, ch, m in derived
             if ch.topic == f"{keys.state()}/@pose"]  # fmt: skip
    assert len(tfs) == len(poses) == len(states)
    for st, tf, pose in zip(states, tfs, poses, strict=True):
        assert (tf.translation.x, tf.translation.y, tf.translation.z) == tuple(st["pose_m"])
        assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == tuple(st["pose_m"])
        assert pose.frame_id == "world" and (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
        # The nose (+x of base_link) points yaw_deg clockwise of world +x, seen from above.
        nose = _rotate(tf.rotation, (1.0, 0.0, 0.0))
        clockwise = -math.degrees(math.atan2(nose[1], nose[0]))
        assert abs((clockwise - st["yaw_deg"] + 180.0) % 360.0 - 180.0) < 1e-6, (clockwise, st["yaw_deg"])
    # And the simulator agrees: its body velocity (x forward, y left), turned by that rotation,
    # is the way its position moved.
    agree = moving = 0
    for a, b, tf in zip(states, states[1:], tfs, strict=False):
        dt = (b["stamp_ns"] - a["stamp_ns"]) / 1e9
        step = np.subtract(b["pose_m"][:2], a["pose_m"][:2])
        body = np.asarray(a["vel_cm_s"], float) / 100.0
        if dt <= 0 or np.linalg.norm(step) / dt < 0.15 or np.linalg.norm(body[:2]) < 0.15:
            continue
        moving += 1
        world = _rotate(tf.rotation, (body[0], body[1], body[2]))[:2]
        agree += float(np.dot(world, step) / (np.linalg.norm(world) * np.linalg.norm(step))) > 0.9
    assert moving >= 5 and agree >= 0.8 * moving, (agree, moving)

    # The JSON topics hold their schema, message by message.
    validators = {
        sch.name: _validator(json.loads(sch.data)) for sch, _, _ in derived if sch.encoding == "jsonschema"
    }
    for sch, ch, m in derived:
        if sch.encoding == "jsonschema":
            errors = _errors(validators[sch.name], json.loads(m.data))
            assert not errors, (ch.topic, m.data, errors)

    # Replay (to another vehicle id, commands included: nothing listens there): every recorded
    # sample, byte for byte, with its encoding and attachment, and none of the derived topics.
    other = Keyspace(vehicle="foxreplay")
    got: list[tuple[str, bytes, str, bytes | None]] = []
    rsub = hub.declare_subscriber(
        other.all(),
        lambda s: got.append(
            (
                str(s.key_expr),
                s.payload.to_bytes(),
                str(s.encoding),
                None if s.attachment is None else s.attachment.to_bytes(),
            )
        ),
    )
    rep = procs.start(
        "-m", "gcs", "replay", str(out), "--speed", "0", "--include-commands", "--wait-subscribers", "15",
        "--no-progress", *zenoh_flags(zenoh_endpoint, False), "--vehicle", other.vehicle, name="replay",
    )  # fmt: skip
    assert Procs.wait_exit(rep, 120) == 0, Procs.output(rep)
    want = [(other.base + r.key[len(keys.base) :], r.payload, r.encoding, r.attachment) for r in raw]
    assert wait_until(lambda: len(got) >= len(want), 30), (len(got), len(want))
    rsub.undeclare()
    assert got == want
