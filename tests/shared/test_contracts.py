"""The design's contracts: action grid, policy view, reward, Mean Safe Flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.grid import STRAIGHT_ACTION, ActionGrid, RcCalibration
from shared.messages import GoCmd, MoveCmd, decode_command, encode
from shared.msf import FlightAccount, summarise
from shared.reward import (
    COLLISION_REWARD,
    free_mask_metric,
    largest_free_region,
    reward_metric,
    reward_relative,
)
from shared.view import METRIC_SPAN_MIN, VIEW_SIZE, depth_to_view, view_from_uint8, view_to_uint8

GRID = ActionGrid()

# ------------------------------------------------------------------ grid


def test_action_24_is_straight() -> None:
    assert GRID.straight_action == STRAIGHT_ACTION == 24
    m = GRID.decode(24)
    assert (m.yaw_deg, m.climb_cm, m.forward_cm) == (0, 0, 40)
    cmds = GRID.step_commands(24)
    assert cmds == [GoCmd(x=40, y=0, z=0, speed=GRID.go_speed)]


@pytest.mark.parametrize(
    ("action", "turn", "climb"),
    [(0, "ccw", 1), (6, "cw", 1), (42, "ccw", -1), (48, "cw", -1)],
)
def test_corners_turn_and_climb_the_right_way(action: int, turn: str, climb: int) -> None:
    m = GRID.decode(action)
    assert math.copysign(1, m.climb_cm) == climb and m.climb_cm != 0
    assert (m.yaw_deg > 0) == (turn == "cw")  # positive yaw = turn right = cw
    cmds = GRID.step_commands(action)
    assert isinstance(cmds[0], MoveCmd) and cmds[0].op == turn
    assert cmds[0].deg == round(3 * GRID.d_psi_deg)
    go = cmds[1]
    assert isinstance(go, GoCmd) and (go.z > 0) == (climb > 0)


def test_yaw_is_whole_degrees_and_go_is_legal_for_every_action() -> None:
    for a in range(GRID.n_actions):
        m = GRID.decode(a)
        assert isinstance(m.yaw_deg, int)
        assert abs(m.yaw_deg - (a % 7 - 3) * GRID.d_psi_deg) <= 0.5
        for height in (None, 30.0, 150.0, 280.0):
            for c in GRID.step_commands(a, height_cm=height):
                # Every command survives the wire codec's validation: legal Tello ranges.
                assert decode_command(encode(c)) == c


def test_height_envelope_clips_climb() -> None:
    go = GRID.step_commands(0, height_cm=279.0, max_height_cm=280.0)[-1]
    assert isinstance(go, GoCmd) and go.z == 1


def test_rc_mode_covers_one_step() -> None:
    cal = RcCalibration(cm_s_per_unit=1.0, deg_s_per_unit=1.0)
    rc = GRID.rc_command(6, period_s=0.5, calib=cal)
    m = GRID.decode(6)
    assert rc.fb * 0.5 == pytest.approx(m.forward_cm, abs=1)
    assert rc.yaw * 0.5 == pytest.approx(m.yaw_deg, abs=1)
    assert rc.ud > 0 and rc.ttl_ms is not None
    with pytest.raises(ValueError, match="lengthen the control period"):
        GRID.rc_command(6, period_s=0.1, calib=cal)


def test_bad_actions_refused() -> None:
    for a in (-1, 49):
        with pytest.raises(ValueError):
            GRID.decode(a)


# ------------------------------------------------------------------ view


def test_view_range_shape_and_orientation() -> None:
    depth = np.linspace(1.0, 10.0, 96 * 128, dtype=np.float32).reshape(96, 128)
    v = depth_to_view(depth, "metric", METRIC_SPAN_MIN)
    assert v.shape == (VIEW_SIZE, VIEW_SIZE) and v.dtype == np.float32
    assert v.min() >= 0.0 and v.max() <= 1.0
    assert v[0, 0] > v[-1, -1]  # near = 1
    assert v.max() == pytest.approx(1.0) and v.min() == pytest.approx(0.0)
    u = view_to_uint8(v)
    assert u.dtype == np.uint8 and np.abs(view_from_uint8(u) - v).max() <= 0.5 / 255 + 1e-6


def test_flat_frame_stays_flat_and_min_span_limits_gain() -> None:
    flat = np.full((96, 128), 4.0, np.float32)
    assert np.all(depth_to_view(flat, "metric", METRIC_SPAN_MIN) == 0.0)
    rng = np.random.default_rng(0)
    # 1 mm of noise on a wall at 4 m is far below the span floor: the view stays nearly flat.
    noisy = flat + rng.normal(0, 0.001, flat.shape).astype(np.float32)
    assert depth_to_view(noisy, "metric", METRIC_SPAN_MIN).max() < 0.01
    # Relative inverse depth (a network's raw output) uses its own scale and span.
    inv = np.tile(np.linspace(0.0, 50.0, 160, dtype=np.float32), (120, 1))
    v = depth_to_view(inv, "inverse", span_min=1.0)
    assert v[:, -1].mean() > 0.99 and v[:, 0].mean() < 0.01


def test_view_handles_inf_and_zero_depth() -> None:
    d = np.full((96, 128), np.inf, np.float32)
    d[:, :64] = 1.0
    d[0, 0] = 0.0
    v = depth_to_view(d, "metric", METRIC_SPAN_MIN)
    assert np.isfinite(v).all() and v[:, :60].mean() > 0.9 and v[:, 70:].mean() < 0.1


# ------------------------------------------------------------------ reward


def _depth_with_free_disc(cx: float, cy: float, r: float = 12.0) -> np.ndarray:
    yy, xx = np.mgrid[0:VIEW_SIZE, 0:VIEW_SIZE]
    d = np.full((VIEW_SIZE, VIEW_SIZE), 1.0, np.float32)
    d[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = 6.0
    return d


def test_free_centre_at_image_centre_gives_100() -> None:
    r, free = reward_metric(_depth_with_free_disc(63.5, 63.5), collided=False)
    assert free.centre is not None and free.distance_px is not None and free.distance_px < 1.0
    assert r == pytest.approx(100.0)


@pytest.mark.parametrize("d", [5.0, 20.0, 40.0])
def test_offset_by_d_gives_100_over_d(d: float) -> None:
    r, free = reward_metric(_depth_with_free_disc(63.5 + d, 63.5), collided=False)
    assert free.distance_px == pytest.approx(d, abs=0.05)
    assert r == pytest.approx(100.0 / d, rel=0.01)


def test_wall_close_in_front_gives_zero() -> None:
    r, free = reward_metric(np.full((96, 128), 0.5, np.float32), collided=False)
    assert r == 0.0 and free.centre is None


def test_collision_gives_minus_10() -> None:
    r, _ = reward_metric(_depth_with_free_disc(63.5, 63.5), collided=True)
    assert r == COLLISION_REWARD == -10.0


def test_largest_region_wins_and_min_area() -> None:
    mask = np.zeros((VIEW_SIZE, VIEW_SIZE), bool)
    mask[0:4, 0:4] = True  # 16 px: below min area on its own
    assert largest_free_region(mask, min_area=32).centre is None
    mask[60:70, 100:120] = True
    free = largest_free_region(mask, min_area=32)
    assert free.area == 200 and free.centre == pytest.approx((109.5, 64.5))


def test_regions_are_8_connected() -> None:
    mask = np.zeros((VIEW_SIZE, VIEW_SIZE), bool)
    for i in range(40):  # a diagonal line: one region only with 8-connectivity
        mask[i, i] = True
    assert largest_free_region(mask, min_area=40).area == 40


def test_metric_mask_works_on_4x3_render() -> None:
    d = np.full((96, 128), 1.0, np.float32)
    d[:, 64:] = np.inf
    m = free_mask_metric(d)
    assert m.shape == (VIEW_SIZE, VIEW_SIZE) and m[:, 70:].all() and not m[:, :60].any()


def test_relative_reward_on_view() -> None:
    view = np.ones((VIEW_SIZE, VIEW_SIZE), np.float32)
    view[54:74, 54:74] = 0.05
    r, _ = reward_relative(view, collided=False)
    assert r == pytest.approx(100.0)


# ------------------------------------------------------------------ MSF and progress


def test_safe_flight_is_horizontal_path_length_until_collision() -> None:
    f = FlightAccount(cell_m=1.0)
    f.add(0, 0, 1.0)
    f.add(3, 4, 2.0)  # 5 m horizontal; climbing does not count
    f.add(3, 4, 0.5)
    assert f.safe_flight_m == pytest.approx(5.0)
    f.collide()
    assert f.add(100, 100) == 0.0 and f.safe_flight_m == pytest.approx(5.0)


def test_cap_and_progress() -> None:
    f = FlightAccount(cap_m=10.0, cell_m=1.0)
    # Circle of radius 1 m: lots of distance, little progress.
    for k in range(200):
        t = k * 2 * math.pi / 50
        f.add(math.cos(t) + 0.5, math.sin(t) + 0.5)
    assert f.capped and f.safe_flight_m == 10.0
    assert f.max_reach_m <= 2.0 + 1e-9 and f.area_m2 <= 9.0
    g = FlightAccount(cell_m=1.0)
    for k in range(11):
        g.add(k * 1.0, 0.0)
    assert g.max_reach_m == pytest.approx(10.0) and g.area_m2 == 11.0


def test_summary() -> None:
    flights = []
    for dist, crash in ((10.0, True), (30.0, False), (20.0, True)):
        f = FlightAccount()
        f.add(0, 0)
        f.add(dist, 0)
        if crash:
            f.collide()
        flights.append(f)
    s = summarise(flights)
    assert (s.runs, s.mean_m, s.max_m, s.min_m, s.collisions) == (3, 20.0, 30.0, 10.0, 2)
    assert s.std_m == pytest.approx(np.std([10, 30, 20]))
    with pytest.raises(ValueError):
        summarise([])
