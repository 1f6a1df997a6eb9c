"""The vehicle model: each command's effect, each refusal, lags, timers, collisions."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from shared.events import Note
from shared.messages import (
    EmergencyCmd,
    GoCmd,
    LandCmd,
    MoveCmd,
    RcCmd,
    StopCmd,
    TakeoffCmd,
)
from sim.vehicle import Phase, Vehicle, wrap_deg
from tests.sim.conftest import WALL_X

DT = 0.02


def run_until(v: Vehicle, pred: Callable[[Vehicle], bool], limit_s: float = 30.0) -> float:
    """Step the model until ``pred(v)`` holds; returns the simulated seconds it took."""
    t0 = v.t
    while not pred(v):
        assert v.t - t0 < limit_s, "condition not reached in simulated time"
        v.step(DT)
    return v.t - t0


def airborne(v: Vehicle) -> None:
    assert v.apply(TakeoffCmd()) is None
    run_until(v, lambda v: v.phase == Phase.FLYING)
    v.pop_events()


def kinds(v: Vehicle) -> list[str]:
    return [note.code for note, _ in v.pop_events()]


def events(v: Vehicle) -> list[tuple[str, str]]:
    """(code, text) of the vehicle's events since the last call."""
    return [(note.code, note.text) for note, _ in v.pop_events()]


def text(note: Note | None) -> str | None:
    return None if note is None else note.text


def test_takeoff_climbs_to_about_a_metre_and_reports(vehicle: Vehicle) -> None:
    assert not vehicle.flying
    assert vehicle.apply(TakeoffCmd()) is None
    assert vehicle.busy
    took = run_until(vehicle, lambda v: v.phase == Phase.FLYING)
    assert 0.95 <= vehicle.pos[2] <= 1.05
    assert 1.0 < took < 5.0
    assert "took_off" in kinds(vehicle)
    assert text(vehicle.apply(TakeoffCmd())) == "error already flying"


def test_refusals_on_the_ground(vehicle: Vehicle) -> None:
    for cmd in (MoveCmd(op="forward", cm=50), MoveCmd(op="cw", deg=90), GoCmd(x=50, y=0, z=0), LandCmd()):
        assert text(vehicle.apply(cmd)) == "error Not flying"
    assert text(vehicle.apply(RcCmd(fb=50, ttl_ms=500))) == "error Not flying"
    # A zero rc is a keep-alive and stop is harmless: neither is an error on the ground.
    assert vehicle.apply(RcCmd(ttl_ms=500)) is None
    assert vehicle.apply(StopCmd()) is None
    vehicle.battery_pct = 8.0
    assert text(vehicle.apply(TakeoffCmd())) == "error battery low (8 %)"


def test_forward_move_is_exact_and_acknowledged(vehicle: Vehicle) -> None:
    airborne(vehicle)
    start = vehicle.pos.copy()
    assert vehicle.apply(MoveCmd(op="forward", cm=100)) is None
    assert vehicle.apply(MoveCmd(op="forward", cm=20)) is not None  # one SDK command at a time
    took = run_until(vehicle, lambda v: not v.busy)
    assert vehicle.pos[0] - start[0] == pytest.approx(1.0, abs=1e-6)
    assert vehicle.pos[1] == pytest.approx(start[1], abs=1e-6)
    assert 1.0 < took < 3.0  # 100 cm at 100 cm/s plus the easing in
    assert ("completed", "ok forward 100") in events(vehicle)


@pytest.mark.parametrize(
    ("op", "delta"),
    [
        ("back", (-0.5, 0, 0)),
        ("left", (0, 0.5, 0)),
        ("right", (0, -0.5, 0)),
        ("up", (0, 0, 0.5)),
        ("down", (0, 0, -0.5)),
    ],
)
def test_linear_moves_in_body_frame(vehicle: Vehicle, op: str, delta: tuple[float, float, float]) -> None:
    airborne(vehicle)
    vehicle.pos[2] = 1.5
    start = vehicle.pos.copy()
    assert vehicle.apply(MoveCmd(op=op, cm=50)) is None  # type: ignore[arg-type]
    run_until(vehicle, lambda v: not v.busy)
    np.testing.assert_allclose(vehicle.pos - start, delta, atol=1e-6)


def test_turns_are_clockwise_positive_and_wrap(vehicle: Vehicle) -> None:
    airborne(vehicle)
    assert vehicle.apply(MoveCmd(op="cw", deg=90)) is None
    took = run_until(vehicle, lambda v: not v.busy)
    assert vehicle.yaw_deg == pytest.approx(90.0, abs=0.01)
    assert 1.0 < took < 2.5
    assert vehicle.apply(MoveCmd(op="cw", deg=180)) is None
    run_until(vehicle, lambda v: not v.busy)
    assert vehicle.yaw_deg == pytest.approx(-90.0, abs=0.01)  # 270 wraps to -90
    assert vehicle.apply(MoveCmd(op="ccw", deg=90)) is None
    run_until(vehicle, lambda v: not v.busy)
    assert abs(wrap_deg(vehicle.yaw_deg + 180.0)) < 0.01


def test_go_is_in_the_body_frame_at_its_speed(vehicle: Vehicle) -> None:
    airborne(vehicle)
    vehicle.yaw_deg = 90.0  # facing south (-y): body x forward = world -y, body y left = world +x
    start = vehicle.pos.copy()
    assert vehicle.apply(GoCmd(x=100, y=50, z=30, speed=50)) is None
    took = run_until(vehicle, lambda v: not v.busy)
    np.testing.assert_allclose(vehicle.pos - start, (0.5, -1.0, 0.3), atol=1e-6)
    assert took > math.sqrt(1.0 + 0.25 + 0.09) / 0.5  # at most 50 cm/s


def test_height_envelope_is_refused_not_clamped(vehicle: Vehicle) -> None:
    airborne(vehicle)
    why = vehicle.apply(MoveCmd(op="up", cm=300))
    assert why is not None and "height envelope" in why.text and why.cause == "envelope"
    why = vehicle.apply(MoveCmd(op="down", cm=100))
    assert why is not None and "height envelope" in why.text and why.code == "refused"
    # rc is a rate command: it stops at the envelope instead.
    assert vehicle.apply(RcCmd(ud=100, ttl_ms=5000)) is None
    run_until(vehicle, lambda v: v.rc_until_s is None, 10)
    assert vehicle.pos[2] == pytest.approx(vehicle.cfg.max_height_m)


def test_rc_follows_a_first_order_lag_then_hovers(vehicle: Vehicle) -> None:
    airborne(vehicle)
    tau = vehicle.cfg.tau_vel_s
    assert vehicle.apply(RcCmd(fb=60, ttl_ms=2000)) is None
    run_until(vehicle, lambda v: v.t >= v.last_cmd_s + tau - 1e-9)
    # After one time constant the speed is about 63 % of the set point (60 cm/s).
    assert vehicle.vel[0] == pytest.approx(0.6 * (1 - math.exp(-1)), rel=0.08)
    run_until(vehicle, lambda v: v.t >= v.last_cmd_s + 1.9)
    assert vehicle.vel[0] == pytest.approx(0.6, rel=0.02)
    assert "hover" not in kinds(vehicle)
    run_until(vehicle, lambda v: v.rc_until_s is None)
    assert "hover" in kinds(vehicle)
    run_until(vehicle, lambda v: abs(v.vel[0]) < 0.01, 3)


def test_rc_yaw_rate_and_stop(vehicle: Vehicle) -> None:
    airborne(vehicle)
    assert vehicle.apply(RcCmd(yaw=50, ttl_ms=1000)) is None
    run_until(vehicle, lambda v: v.t >= v.last_cmd_s + 0.9)
    assert vehicle.yaw_rate == pytest.approx(50.0, rel=0.05)
    assert vehicle.yaw_deg > 30.0
    assert vehicle.apply(StopCmd()) is None
    run_until(vehicle, lambda v: abs(v.yaw_rate) < 0.5, 2)
    # stop also ends a running SDK move at once.
    assert vehicle.apply(MoveCmd(op="forward", cm=300)) is None
    vehicle.step(0.5)
    assert vehicle.apply(StopCmd()) is None
    assert not vehicle.busy


def test_land_and_emergency(vehicle: Vehicle) -> None:
    airborne(vehicle)
    assert vehicle.apply(LandCmd()) is None
    took = run_until(vehicle, lambda v: v.phase == Phase.LANDED)
    assert vehicle.pos[2] == pytest.approx(0.0)
    assert 1.5 < took < 3.5  # 1 m at 0.5 m/s plus the lag
    assert ("landed", "landed") in events(vehicle)
    airborne(vehicle)
    assert vehicle.apply(EmergencyCmd()) is None
    assert vehicle.phase == Phase.FALLING
    took = run_until(vehicle, lambda v: v.phase == Phase.LANDED, 3)
    assert took == pytest.approx(math.sqrt(2 * 1.0 / 9.81), abs=0.05)  # free fall from 1 m
    ev = events(vehicle)
    assert ev[0][0] == "emergency" and ev[-1] == ("landed", "emergency: fell to the ground")


def test_auto_land_after_fifteen_silent_seconds(vehicle: Vehicle) -> None:
    airborne(vehicle)
    t_cmd = vehicle.last_cmd_s
    run_until(vehicle, lambda v: v.phase == Phase.LANDING, 20)
    assert vehicle.t - t_cmd == pytest.approx(15.0, abs=0.05)
    ev = events(vehicle)
    assert ev[0][0] == "land" and "15 s" in ev[0][1]
    assert vehicle.state_msg().landing_cause == "auto_land"
    run_until(vehicle, lambda v: v.phase == Phase.LANDED)


def test_commands_keep_it_alive_and_battery_drains(vehicle: Vehicle) -> None:
    airborne(vehicle)
    b0 = vehicle.battery_pct
    for _ in range(4):
        run_until(vehicle, lambda v: v.t - v.last_cmd_s >= 10.0)
        assert vehicle.apply(RcCmd(ttl_ms=500)) is None
    assert vehicle.phase == Phase.FLYING
    drained = b0 - vehicle.battery_pct
    assert drained == pytest.approx(40.0 * vehicle.cfg.drain_flying_pct_s, rel=0.05)
    vehicle.battery_pct = vehicle.cfg.battery_land_pct + 0.001
    run_until(vehicle, lambda v: v.phase == Phase.LANDING, 2)
    assert any(code == "land" and "battery" in r for code, r in events(vehicle))


def test_telemetry_names_a_landing_the_vehicle_began_itself_until_the_next_takeoff(vehicle: Vehicle) -> None:
    airborne(vehicle)
    assert vehicle.state_msg().landing_cause is None
    # A rule's landing (the sim's pilot-loss failsafe): named while descending and once down.
    assert vehicle.failsafe_land("pilot_lost") is None
    assert vehicle.state_msg().flying and vehicle.state_msg().landing_cause == "pilot_lost"
    run_until(vehicle, lambda v: v.phase == Phase.LANDED)
    assert vehicle.state_msg().landing_cause == "pilot_lost"
    # A take-off ends it; a commanded landing is the command's, also when a rule joins in.
    airborne(vehicle)
    assert vehicle.state_msg().landing_cause is None
    assert vehicle.apply(LandCmd()) is None
    assert vehicle.failsafe_land("pilot_lost") is None
    run_until(vehicle, lambda v: v.phase == Phase.LANDED)
    assert vehicle.state_msg().landing_cause is None
    # On the ground there is nothing to land: refused, and nothing named.
    assert text(vehicle.failsafe_land("battery")) == "error Not flying"
    assert vehicle.state_msg().landing_cause is None
    # The vehicle's own rules: a low battery.
    airborne(vehicle)
    vehicle.battery_pct = vehicle.cfg.battery_land_pct
    run_until(vehicle, lambda v: v.phase == Phase.LANDING, 2)
    assert vehicle.state_msg().landing_cause == "battery"


def test_flying_into_a_wall_stops_short_and_reports(vehicle: Vehicle) -> None:
    airborne(vehicle)
    vehicle.pos[0] = WALL_X - 2.0
    assert vehicle.apply(MoveCmd(op="forward", cm=500)) is None
    run_until(vehicle, lambda v: v.collided, 5)
    grow = vehicle.cfg.grow_m[0]
    assert WALL_X - grow - 0.02 < vehicle.pos[0] < WALL_X - grow
    assert not vehicle.busy and vehicle.flying
    ev = dict(events(vehicle))
    assert "collision" in ev and "aborted" in ev["interrupted"]
    s = vehicle.state_msg()
    assert s.collided is True and s.pose_m is not None
    # It can fly away again; a new take-off clears the flag.
    assert vehicle.apply(MoveCmd(op="back", cm=50)) is None
    run_until(vehicle, lambda v: not v.busy)
    assert vehicle.pos[0] < WALL_X - 0.5


def test_state_message_fields(vehicle: Vehicle) -> None:
    s = vehicle.state_msg()
    assert s.flying is False and s.battery_pct == 100.0 and s.collided is False
    airborne(vehicle)
    vehicle.apply(MoveCmd(op="forward", cm=100))
    vehicle.step(0.5)
    s = vehicle.state_msg()
    assert s.flying and s.vel_cm_s[0] > 20 and abs(s.vel_cm_s[1]) < 1e-6
    assert s.height_cm == pytest.approx(100.0, abs=2) and s.tof_cm == pytest.approx(100.0, abs=2)
    assert s.pose_m is not None and len(s.pose_m) == 3
