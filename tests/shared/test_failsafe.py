"""The shared pilot-loss rule on explicit times, in both arming modes (edge and simulator)."""

from __future__ import annotations

import pytest

from shared.events import Note
from shared.failsafe import Action, PilotLoss, Stage


def _run(rule: PilotLoss, times: list[float], beat_until: float | None = None) -> list[tuple[float, Action]]:
    """Tick at ``times`` (heartbeats each tick up to ``beat_until``); the actions and when."""
    out: list[tuple[float, Action]] = []
    for t in times:
        if beat_until is not None and t <= beat_until:
            rule.watch.heartbeat(t)
        v = rule.tick(t, True)
        if v.action is not None:
            out.append((t, v.action))
    return out


TICKS = [round(0.05 * i, 2) for i in range(1, 241)]  # 12 s at 20 Hz


@pytest.mark.parametrize("require_seen", [False, True])
def test_present_pilot_that_goes_silent_hovers_at_1s_and_lands_at_5s(require_seen: bool) -> None:
    rule = PilotLoss(1.0, 5.0, require_seen=require_seen)
    rule.watch.set_alive(True, 0.0)
    rule.watch.heartbeat(0.0)
    rule.takeoff(0.0)
    acts = _run(rule, TICKS, beat_until=2.0)
    assert acts == [(3.0, Action.HOVER), (7.0, Action.LAND)]
    assert rule.stage is Stage.LANDING


def test_edge_mode_counts_from_takeoff_even_with_no_pilot_ever() -> None:
    # The edge's choice: a flying drone with nobody in command is landed (e.g. a restarted edge).
    rule = PilotLoss(1.0, 5.0, require_seen=False)
    rule.takeoff(0.0)
    assert _run(rule, TICKS) == [(1.0, Action.HOVER), (5.0, Action.LAND)]


def test_sim_mode_never_arms_without_a_pilot_then_arms_from_first_sight() -> None:
    rule = PilotLoss(1.0, 5.0, require_seen=True)
    rule.takeoff(0.0)
    assert _run(rule, TICKS[:100]) == []  # 5 s of a plain script flying: nothing
    assert rule.armed_at is None
    # A pilot's token appears at 5.5 s (no heartbeat yet): counted from that sight, not from take-off.
    rule.watch.set_alive(True, 5.5)
    later = [t for t in TICKS if t >= 5.5]
    assert _run(rule, later) == [(6.5, Action.HOVER), (10.5, Action.LAND)]


def test_sim_mode_arms_at_takeoff_on_a_recent_heartbeat_only() -> None:
    rule = PilotLoss(1.0, 5.0, require_seen=True)
    rule.watch.heartbeat(0.0)
    rule.takeoff(0.5)
    assert rule.armed_at == 0.5
    stale = PilotLoss(1.0, 5.0, require_seen=True)
    stale.watch.heartbeat(0.0)  # a pilot that died long before this take-off
    stale.takeoff(30.0)
    assert stale.armed_at is None
    assert _run(stale, [30.0 + t for t in TICKS]) == []
    # Landing disarms: the next flight decides afresh.
    rule.landed()
    assert rule.armed_at is None and rule.tick(100.0, True).action is None


def test_liveliness_loss_counts_even_with_heartbeats_and_pilot_back_is_said() -> None:
    rule = PilotLoss(1.0, 5.0, require_seen=True)
    rule.watch.set_alive(True, 0.0)
    rule.takeoff(0.0)
    rule.watch.set_alive(False, 1.0)
    for t in (1.2, 1.5, 1.9):
        rule.watch.heartbeat(t)
        assert rule.tick(t, True).action is None
    rule.watch.heartbeat(2.0)
    v = rule.tick(2.0, True)
    assert v.action is Action.HOVER and "no pilot liveliness" in v.events[0].text
    assert (v.events[0].code, v.events[0].cause) == ("hover", "pilot_lost")
    rule.watch.set_alive(True, 2.1)
    rule.watch.heartbeat(2.1)
    v = rule.tick(2.1, True)
    assert v.action is None and v.events == [
        Note("pilot_back", "pilot back: heartbeat and liveliness present")
    ]


def test_operator_in_command_suspends_the_rule_and_release_restarts_the_count() -> None:
    rule = PilotLoss(1.0, 5.0)
    rule.watch.set_alive(True, 0.0)
    rule.watch.heartbeat(0.0)
    rule.takeoff(0.0)
    assert rule.tick(20.0, False).action is None  # the operator flies: the pilot's silence is moot
    rule.released(20.0)  # the pilot (still alive) takes over now
    assert rule.tick(20.5, True).action is None
    assert rule.tick(21.0, True).action is Action.HOVER


def test_zero_switches_steps_off() -> None:
    off = PilotLoss(0.0, 0.0)
    off.takeoff(0.0)
    assert not off.enabled and _run(off, TICKS) == []
    land_only = PilotLoss(0.0, 2.0)
    land_only.takeoff(0.0)
    assert _run(land_only, TICKS) == [(2.0, Action.LAND)]
    hover_only = PilotLoss(1.0, 0.0)
    hover_only.takeoff(0.0)
    assert _run(hover_only, TICKS) == [(1.0, Action.HOVER)]


def test_missing_on_the_ground_and_in_flight() -> None:
    rule = PilotLoss(1.0, 5.0)
    assert not rule.missing(10.0)  # on the ground: measured from now
    rule.takeoff(10.0)
    assert not rule.missing(10.5) and rule.missing(11.0)


def test_operator_loss_counts_only_while_latched_and_only_once_a_token_was_seen() -> None:
    from shared.failsafe import OperatorLoss

    rule = OperatorLoss(1.0, 3.0)
    # A one-shot `gcs op` latch (no token ever): never landed for it.
    rule.follow(0.0, True, True)
    assert _run(rule, [t / 10 for t in range(0, 100)]) == []
    # A console with a token takes the latch, then dies: hover at 1 s, land at 3 s from its death.
    rule = OperatorLoss(1.0, 3.0)
    rule.watch.set_alive(True, 10.0)
    rule.follow(10.0, True, True)
    assert rule.tick(10.5, True).action is None
    rule.watch.set_alive(False, 11.0)
    v = rule.tick(12.0, True)
    assert v.action is Action.HOVER and (v.events[0].code, v.events[0].cause) == ("hover", "operator_lost")
    assert "no operator liveliness" in v.events[0].text
    v = rule.tick(14.0, True)
    assert v.action is Action.LAND and v.events[0].cause == "operator_lost"
    # Released (or landed): the rule stops counting; heartbeats are never asked of an operator.
    rule = OperatorLoss(1.0, 3.0)
    rule.watch.set_alive(True, 0.0)
    rule.follow(0.0, True, True)
    assert rule.tick(5.0, True).action is None  # token up, no heartbeat at all: present
    rule.follow(5.0, True, False)
    rule.watch.set_alive(False, 5.1)
    assert rule.tick(9.0, True).action is None
