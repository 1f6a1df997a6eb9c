"""The edge relay on real sockets: Zenoh test pilot -> edge -> UDP -> Tello emulator -> vehicle."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import time
import typing
from typing import Any

import numpy as np
import pytest

from edge.failsafe import FailsafeConfig
from edge.relay import EdgeConfig
from edge.tello import TelloConfig
from shared.events import Note
from shared.messages import (
    EmergencyCmd,
    GoCmd,
    LandCmd,
    MoveCmd,
    RcCmd,
    ReleaseCmd,
    StopCmd,
    TakeoffCmd,
    encode,
    now_ns,
)
from shared.transport import wait_until
from sim.tello import OpenSpace
from sim.vehicle import Vehicle, wrap_deg

from .conftest import Rig


def _moving(rig: Rig) -> bool:
    return float(np.linalg.norm(rig.vehicle.vel)) > 0.05


def _still(rig: Rig) -> bool:
    return float(np.linalg.norm(rig.vehicle.vel)) < 0.02


def test_takeoff_state_video_rc_ttl_and_land(rig_factory: Any) -> None:
    rig: Rig = rig_factory()
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    p.wait_event("took_off")
    # State flows with the flying flag, the extras and the labelled distance estimate.
    assert wait_until(lambda: (s := p.newest_state()) is not None and s.flying and s.height_cm > 50, 5.0)
    st = p.newest_state()
    assert st is not None and st.extra is not None
    assert {"templ", "temph", "baro", "agz", "est_distance_m", "est_x_m", "est_y_m"} <= set(st.extra)
    # Video: JPEG frames from the H.264 stream.
    assert wait_until(lambda: rig.edge.frames_published > 5, 5.0)
    # rc moves the vehicle; its ttl expiring makes the edge hover (rc 0 0 0 0), announced.
    t0 = now_ns()
    p.send(RcCmd(fb=60, ttl_ms=400))
    assert wait_until(lambda: _moving(rig), 2.0)
    p.wait_event("hover", "rc ttl expired", 2.0, since_ns=t0, cause="rc_ttl")
    assert wait_until(lambda: _still(rig), 3.0)
    # A move is accepted when sent and completed when the Tello says ok, each answer naming the
    # command by session and seq (the pilot's step mode ends a move on it); distance estimates grow.
    t1 = now_ns()
    move = p.send(MoveCmd(op="forward", cm=30))
    done = p.wait_answer(move, "completed", 6.0)
    assert done.origin == "edge" and done.cmd_kind == "move" and p.answer(move, "accepted") is not None
    assert wait_until(lambda: rig.edge.distance.acknowledged_m >= 0.3, 6.0)
    go = p.send(GoCmd(x=30, y=0, z=20, speed=60))
    p.wait_answer(go, "completed", 8.0)
    completed = [e.cmd_seq for e in p.events if e.stamp_ns >= t1 and e.code == "completed"]
    assert completed == [move.seq, go.seq]
    land = p.send(LandCmd())
    p.wait_answer(land, "completed", 10.0)
    p.wait_event("landed", "estimate", 10.0)
    assert not rig.vehicle.flying


def test_refusals_preflight_envelope_and_stale(rig_factory: Any) -> None:
    class NoImu(Vehicle):
        refuse = True

        def apply(self, cmd: Any) -> Note | None:
            if isinstance(cmd, TakeoffCmd) and self.refuse:
                return Note("refused", "error No valid imu", "no_valid_imu")
            return super().apply(cmd)

    veh = NoImu(OpenSpace())
    rig: Rig = rig_factory(vehicle=veh, max_height_cm=150.0, rc_max=50)
    p = rig.pilot
    p.alive()
    p.heartbeat()
    assert wait_until(lambda: rig.edge._sdk_ready.is_set() and not rig.edge.preflight(), 5.0)
    # The drone's own refusal: its words for people, its meaning as a cause (tello_cause).
    up = p.send(TakeoffCmd())
    refused = p.wait_answer(up, "refused")
    assert refused.cause == "no_valid_imu" and "No valid imu" in refused.text
    # Pre-flight: a low battery keeps it on the ground.
    veh.battery_pct = 20.0
    assert wait_until(lambda: any("battery" in r for r in rig.edge.preflight()), 3.0)
    up = p.send(TakeoffCmd())
    assert p.wait_answer(up, "refused").cause == "preflight"
    veh.battery_pct = 90.0
    veh.refuse = False
    rig.fly()
    # Moves on the ground would be refused; in the air the height envelope refuses climbing above it.
    climb = p.send(MoveCmd(op="up", cm=100))
    assert p.wait_answer(climb, "refused").cause == "envelope"
    # rc beyond the configured bound is scaled down as a whole (same direction), and said.
    t0 = now_ns()
    p.send(RcCmd(fb=100, yaw=-40, ttl_ms=300))
    p.wait_event("rc_scaled", "scaled to |stick| <=50", since_ns=t0)
    # The event can arrive before the vehicle has started to move, so wait for the ttl's end itself
    # (seen in CI: "still" held at once, then the 300 ms of rc ran on under the next checks).
    p.wait_event("hover", "rc ttl expired", 3.0, since_ns=t0, cause="rc_ttl")
    assert wait_until(lambda: _still(rig), 3.0)  # hovering again
    # Stale (older than its ttl on arrival) and replayed commands are dropped. Over Zenoh the age
    # comes from the sample's HLC timestamp; a command queued for 2 s is handed in as it would arrive.
    old = RcCmd(fb=50, ttl_ms=100, seq=10_000, stamp_ns=now_ns() - 2_000_000_000, session="test-pilot")
    rig.edge.handle(old, "pilot", now_ns(), sent_ns=old.stamp_ns)
    p.wait_event("refused", cause="stale")
    p.send(RcCmd(fb=0, ttl_ms=200, seq=0))
    replay = RcCmd(fb=50, ttl_ms=500, seq=1, stamp_ns=now_ns(), session="test-pilot")
    p.put_raw(encode(replay))
    p.wait_event("refused", cause="replayed")
    # Neither the stale nor the replayed rc (fb=50) may set the vehicle moving.
    assert not wait_until(lambda: _moving(rig), 0.8)


def test_operator_latch_release_and_emergency(rig_factory: Any) -> None:
    rig: Rig = rig_factory()
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    p.send(StopCmd(), "operator")
    p.wait_event("operator_latched")
    locked = p.send(RcCmd(fb=50, ttl_ms=500))
    assert p.wait_answer(locked, "refused").cause == "latched"
    assert _still(rig)
    release = p.send(ReleaseCmd(), "operator")
    p.wait_event("operator_released")
    p.wait_answer(release, "completed", source="operator")
    p.send(RcCmd(fb=50, ttl_ms=800))
    assert wait_until(lambda: _moving(rig), 2.0)
    # Emergency goes through at once, from any source, even past the pilot's queue.
    p.send(MoveCmd(op="forward", cm=200))
    t1 = time.monotonic()
    stop = p.send(EmergencyCmd())
    assert wait_until(lambda: not rig.vehicle.flying, 3.0)
    assert time.monotonic() - t1 < 3.0
    p.wait_answer(stop, "completed")
    p.wait_event("emergency")


def test_junk_heartbeats_are_counted_apart_and_are_no_sign_of_life(rig_factory: Any) -> None:
    rig: Rig = rig_factory()
    p = rig.pilot
    # Unknown fields are allowed (forward compatibility), so the junk is unparsable or another schema.
    for payload in (b"", b"{", json.dumps({"v": 99}).encode()):
        p.put_raw_heartbeat(payload)
    heartbeat_drops = lambda: sum(n for k, n in rig.edge.drops.counts.items() if k.startswith("heartbeat_"))  # noqa: E731
    assert wait_until(lambda: heartbeat_drops() == 3, 5.0), dict(rig.edge.drops.counts)
    assert rig.edge.rules.pilot.last_heartbeat is None
    # A real one counts.
    p.heartbeat()
    assert wait_until(lambda: rig.edge.rules.pilot.last_heartbeat is not None, 5.0)


def test_malformed_flood_valid_ones_still_get_through(rig_factory: Any) -> None:
    rig: Rig = rig_factory()
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    junk = [
        b"",
        b"\xff\xfe\x00",
        b"{",
        b"[]",
        json.dumps({"kind": "rc", "lr": 500, "fb": 0, "ud": 0, "yaw": 0, "ttl_ms": 100}).encode(),
        json.dumps({"kind": "warp", "x": 1}).encode(),
        json.dumps({"kind": "move", "op": "forward", "cm": 5}).encode(),
        json.dumps({"kind": "go", "x": 1, "y": 1, "z": 1, "speed": 50}).encode(),
        json.dumps({"v": 99, "kind": "land"}).encode(),
        b"x" * 300_000,
    ]
    yaw0 = rig.vehicle.yaw_deg
    for i in range(400):
        p.put_raw(junk[i % len(junk)])
        if i == 200:
            p.send(RcCmd(yaw=60, ttl_ms=1000))
    # The rc turned the vehicle: its heading changed (a lasting effect, unlike the yaw rate, which its
    # 1 s ttl ends, maybe before a loaded machine gets here).
    turned = lambda: abs(wrap_deg(rig.vehicle.yaw_deg - yaw0)) > 5  # noqa: E731
    assert wait_until(turned, 5.0), "valid rc lost in the flood"
    # Every piece of junk reached the edge and was refused (counted as it is handled, behind the rc).
    assert wait_until(lambda: rig.edge.drops.total >= 390, 10.0), rig.edge.drops.total
    # Rejections are announced, but rate-limited (no event flood).
    assert wait_until(lambda: any(e.code == "refused" for e in list(p.events)), 5.0)
    rejected = [e for e in p.events if e.code == "refused"]
    assert 1 <= len(rejected) < 60


def _landing(p: Any) -> tuple[bool, str | None] | None:
    """(flying, landing_cause) of the edge's newest state."""
    st = p.newest_state()
    return None if st is None else (st.flying, st.landing_cause)


def test_pilot_silence_hovers_then_lands(rig_factory: Any) -> None:
    rig: Rig = rig_factory(pilot_hover_s=0.5, pilot_land_s=1.5)
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    # Heartbeat stops but liveliness stays (a hung pilot): hover, then land.
    p.send(RcCmd(fb=40, ttl_ms=1000))
    assert wait_until(lambda: _moving(rig), 2.0)
    t0 = now_ns()
    p.heartbeat(False)
    p.wait_event("hover", "no pilot heartbeat", 2.0, since_ns=t0, cause="pilot_lost")
    assert wait_until(lambda: _still(rig), 2.0)
    p.wait_event("land", "-> land", 3.0, since_ns=t0, cause="pilot_lost")
    # Telemetry names the failsafe's landing (typed) from its start (the vehicle model's own test
    # checks the descent frame by frame; here the test may see the first state late, under load)
    # until it is down, and after.
    assert wait_until(lambda: _landing(p) in ((True, "pilot_lost"), (False, "pilot_lost")), 3.0), (
        p.newest_state()
    )
    assert wait_until(lambda: not rig.vehicle.flying, 6.0)
    assert wait_until(lambda: _landing(p) == (False, "pilot_lost"), 4.0), p.newest_state()


def test_pilot_liveliness_loss_and_battery_land(rig_factory: Any) -> None:
    rig: Rig = rig_factory(pilot_hover_s=0.5, pilot_land_s=30.0)
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    t0 = now_ns()
    p.alive(False)
    p.wait_event("hover", "no pilot liveliness", 2.0, since_ns=t0, cause="pilot_lost")
    p.alive(True)
    p.wait_event("pilot_back", since_ns=t0)
    # Battery at 15 %: land.
    rig.vehicle.battery_pct = 15.0
    p.wait_event("land", "battery", 3.0, since_ns=t0, cause="battery")
    assert wait_until(lambda: not rig.vehicle.flying, 6.0)
    assert wait_until(lambda: _landing(p) == (False, "battery"), 4.0), p.newest_state()
    # A take-off ends it.
    rig.vehicle.battery_pct = 100.0
    assert wait_until(lambda: not rig.edge.preflight(), 5.0), rig.edge.preflight()
    p.send(TakeoffCmd())
    assert wait_until(lambda: _landing(p) == (True, None), 10.0), p.newest_state()


def test_drone_link_cut_and_restored(rig_factory: Any) -> None:
    rig: Rig = rig_factory(link_timeout_s=0.5)
    p = rig.pilot
    assert wait_until(lambda: rig.edge._sdk_ready.is_set() and not rig.edge.rules.link_silent, 5.0)
    t0 = now_ns()
    rig.emu.stop()
    p.wait_event("link_lost", "drone link silent", 3.0, since_ns=t0)
    rig.restart_emulator()
    p.wait_event("link_up", "drone link back", 5.0, since_ns=t0)
    p.wait_event("link_up", "SDK mode", 5.0, since_ns=t0)
    n = rig.edge.frames_published
    assert wait_until(lambda: rig.edge.frames_published > n + 3, 5.0), "video did not resume"


def test_keepalive_holds_off_the_drones_auto_land(rig_factory: Any) -> None:
    from sim.vehicle import VehicleConfig

    # The drone lands by itself 2 s (15 s on the real one) after the last command it received.
    veh = Vehicle(OpenSpace(), VehicleConfig(auto_land_s=2.0))
    rig: Rig = rig_factory(vehicle=veh, keepalive_s=0.5)
    p = rig.pilot
    p.alive()
    p.heartbeat()
    rig.fly()
    assert not wait_until(lambda: not veh.flying, 4.0), "auto-landed although the edge kept it alive"
    sent = rig.edge.client.sent
    assert wait_until(lambda: rig.edge.client.sent > sent, 2.0)


def test_edge_started_under_a_flying_drone_arms_its_failsafes(rig_factory: Any) -> None:
    # The edge restarts mid-flight and no pilot is there: it must notice the drone flies and land it.
    veh = Vehicle(OpenSpace())
    veh.reset((0.0, 0.0, 1.2), 0.0, flying=True)
    rig: Rig = rig_factory(vehicle=veh, pilot_hover_s=0.5, pilot_land_s=1.5)
    p = rig.pilot
    p.wait_event("airborne", timeout_s=5.0)
    p.wait_event("land", timeout_s=5.0, cause="pilot_lost")
    assert wait_until(lambda: not veh.flying, 8.0)


# ------------------------------------------------------------ the program's command line


def _edge_help() -> str:
    from edge.__main__ import build_parser

    return re.sub(r"\s+", " ", build_parser().format_help())


@pytest.mark.parametrize(
    ("cls", "prefix", "skip"),
    [
        (TelloConfig, "tello_", "TELLO_SKIP"),
        (EdgeConfig, "", "EDGE_SKIP"),
        (FailsafeConfig, "", "FAILSAFE_SKIP"),
    ],
)
def test_edge_help_states_each_config_default_as_the_class_has_it(cls: type, prefix: str, skip: str) -> None:
    """Every field is a flag (or deliberately skipped), and --help states the dataclass's default."""
    import edge.__main__ as em

    text = _edge_help()
    skipped = getattr(em, skip)
    defaults, hints = cls(), typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):  # EdgeConfig's nested configs: their own flags
            continue
        flag = re.compile(rf" {re.escape('--' + (prefix + f.name).replace('_', '-'))}[ ,]")
        if f.name in skipped:
            assert not flag.search(text), f"{f.name} is skipped but on the command line"
            continue
        m = flag.search(text, text.index("options:"))  # its help entry, not the usage line
        assert m, f"{f.name} missing from --help"
        shown = text[m.end() :].split("(default: ", 1)[1].split(")", 1)[0]
        assert shown == str(getattr(defaults, f.name)), (f.name, shown)
    assert "failsafes (0 switches a rule off):" in text


def test_edge_flags_land_in_their_config_fields() -> None:
    from edge.__main__ import build_parser, config_from_args

    parser = build_parser()
    assert config_from_args(parser.parse_args([])) == EdgeConfig()
    cfg = config_from_args(
        parser.parse_args(
            [
                "--tello-ip", "10.0.0.5", "--tello-cmd-port", "9001", "--tello-state-port", "9002",
                "--tello-video-port", "9003", "--tello-local-port", "9004", "--bind-ip", "127.0.0.1",
                "--no-video", "--jpeg-quality", "70", "--video-stall-s", "0.5", "--takeover-s", "1",
                "--rc-max", "50", "--pilot-hover-s", "0", "--max-height-cm", "180", "--keepalive-s", "3",
            ]
        )
    )  # fmt: skip
    tello = TelloConfig(ip="10.0.0.5", cmd_port=9001, state_port=9002, video_port=9003, local_cmd_port=9004)
    # --no-video also lets a takeoff go without video (require_video is derived, not a flag).
    fs = FailsafeConfig(rc_max=50, pilot_hover_s=0, max_height_cm=180, keepalive_s=3, require_video=False)
    assert cfg == EdgeConfig(
        tello=tello,
        failsafe=fs,
        bind_ip="127.0.0.1",
        video=False,
        jpeg_quality=70,
        video_stall_s=0.5,
        takeover_s=1.0,
    )
    assert config_from_args(parser.parse_args(["--tello-local-cmd-port", "7"])).tello.local_cmd_port == 7
    assert config_from_args(parser.parse_args(["--video"])).failsafe.require_video


@pytest.mark.parametrize(
    ("flags", "words"),
    [
        (["--tello-cmd-port", "70000"], "--tello-cmd-port 70000 is not a port (0..65535)"),
        (["--tello-local-port", "-1"], "--tello-local-cmd-port -1 is not a port (0..65535)"),
        (["--jpeg-quality", "101"], "--jpeg-quality 101 is not a JPEG quality (1..100)"),
    ],
)
def test_edge_refuses_a_bad_value_in_one_line_with_exit_code_2(flags: list[str], words: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "edge", "--tello-ip", "127.0.0.1", "--no-multicast", *flags],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].endswith(words), r.stderr
