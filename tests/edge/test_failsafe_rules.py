"""Each failsafe rule on its own, on explicit times (the relay tests show them acting on real links)."""

from __future__ import annotations

from edge.failsafe import Action, FailsafeConfig, Failsafes, bound_rc

LEVEL = (0.0, 0.0, -1000.0)


def _flying(**cfg: float) -> Failsafes:
    f = Failsafes(FailsafeConfig(**cfg))  # type: ignore[arg-type]
    f.pilot.set_alive(True, 0.0)
    f.pilot.heartbeat(0.0)
    f.takeoff(0.0)
    return f


def test_pilot_heartbeat_silence_hovers_at_1s_lands_at_5s() -> None:
    f = _flying()
    for t in (0.2, 0.4, 0.6):
        f.pilot.heartbeat(t)
        assert f.tick(t, True, 0.0).action is None
    assert f.tick(1.5, True, 0.0).action is None  # 0.9 s since the last beat
    v = f.tick(1.65, True, 0.0)
    assert v.action is Action.HOVER and "no pilot heartbeat" in v.events[0].text
    assert f.tick(3.0, True, 0.0).action is None  # hover once, not every tick
    v = f.tick(5.65, True, 0.0)
    assert v.action is Action.LAND
    assert f.tick(7.0, True, 0.0).action is None


def test_pilot_liveliness_loss_counts_even_with_heartbeats() -> None:
    f = _flying()
    f.pilot.set_alive(False, 2.0)
    for t in (2.2, 2.5, 2.9):
        f.pilot.heartbeat(t)
        assert f.tick(t, True, 0.0).action is None
    f.pilot.heartbeat(3.0)
    v = f.tick(3.0, True, 0.0)
    assert v.action is Action.HOVER and "liveliness" in v.events[0].text
    f.pilot.set_alive(True, 3.1)
    f.pilot.heartbeat(3.1)
    v = f.tick(3.1, True, 0.0)
    assert v.action is None and "pilot back" in v.events[0].text


def test_operator_in_command_suspends_the_pilot_rule_and_ground_ignores_it() -> None:
    f = _flying()
    assert f.tick(10.0, False, 0.0).action is None
    g = Failsafes()
    assert g.tick(10.0, True, 0.0).action is None  # not flying


def test_battery_height_time_and_collision() -> None:
    f = _flying(max_height_cm=200.0, max_flight_s=60.0)
    assert f.on_state(1.0, 50.0, 100.0, 0.0, 0.0, LEVEL).action is None
    v = f.on_state(2.0, 15.0, 100.0, 0.0, 0.0, LEVEL)
    assert v.action is Action.LAND and "battery 15 %" in v.events[0].text
    assert f.on_state(2.1, 14.0, 100.0, 0.0, 0.0, LEVEL).action is None
    v = f.on_state(3.0, 50.0, 250.0, 0.0, 0.0, LEVEL)
    assert v.action is Action.HOVER and f.above_ceiling
    v = f.on_state(5.0, 50.0, 100.0, 0.0, 0.0, (-2500.0, 0.0, -1000.0))
    assert v.action is Action.HOVER and v.events[0].code == "collision"
    v = f.on_state(7.0, 50.0, 100.0, 45.0, 0.0, LEVEL)
    assert v.events and "tilt" in v.events[0].text
    f.pilot.heartbeat(61.0)
    v = f.tick(61.0, True, 0.0)
    assert v.action is Action.LAND and any(
        "flight time" in n.text and n.cause == "flight_time" for n in v.events
    )


def test_rules_switch_off_with_zero() -> None:
    f = _flying(
        pilot_hover_s=0, pilot_land_s=0, battery_land_pct=0, collision_accel_mg=0, collision_tilt_deg=0
    )
    assert f.tick(100.0, True, 0.0).action is None
    assert f.on_state(100.0, 5.0, 100.0, 60.0, 0.0, (5000.0, 0.0, 0.0)).action is None


def test_link_silence_and_return_are_announced_once() -> None:
    f = Failsafes()
    assert "state arriving" in f.tick(0.0, True, 0.1).events[0].text
    assert "link silent" in f.tick(1.0, True, 1.5).events[0].text
    assert not f.tick(1.1, True, 1.6).events
    assert "link back" in f.tick(2.0, True, 0.05).events[0].text


def test_preflight_reasons() -> None:
    f = Failsafes()
    assert f.preflight(80.0, 50.0, 0.1, 0.1) == []
    why = f.preflight(20.0, 90.0, 3.0, 9.0)
    assert len(why) == 4 and any("battery" in w for w in why) and any("video" in w for w in why)
    assert f.preflight(None, None, 0.1, 0.1) == ["battery unknown"]


def test_rc_bound_keeps_direction() -> None:
    assert bound_rc(10, -20, 30, 40, 100) == ((10, -20, 30, 40), False)
    sticks, scaled = bound_rc(100, -50, 0, 25, 50)
    assert scaled and sticks == (50, -25, 0, 12)


def test_dead_reckoning_follows_the_simulators_axes() -> None:
    from edge.failsafe import DistanceEstimate

    d = DistanceEstimate()
    # 1 m forward at yaw 0 (+x), then 1 m forward at yaw 90 (clockwise: facing -y), 10 Hz states.
    for i in range(11):
        d.on_velocity(i * 0.1, 100.0, 0.0, True, 0.0)
    for i in range(1, 11):
        d.on_velocity(1.0 + i * 0.1, 100.0, 0.0, True, 90.0)
    assert abs(d.x_m - 1.0) < 1e-6 and abs(d.y_m + 1.0) < 1e-6 and abs(d.integrated_m - 2.0) < 1e-6
    # On the ground nothing is integrated.
    d.on_velocity(3.0, 100.0, 0.0, False, 0.0)
    d.on_velocity(3.1, 100.0, 0.0, False, 0.0)
    assert abs(d.integrated_m - 2.0) < 1e-6
