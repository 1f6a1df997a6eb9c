"""The pilot's reflex (gcs.pilot.reflex): clearances, pass / veto / turn / forced, and its two users.

The reflex reads a metric depth image; these tests make the image by hand (a wall at a known
distance over a known part of the view), so each expected decision follows from the geometry.
The evaluation's use (``gcs eval --reflex``) flies the real simulator env, whose ``turn`` is the
move the pilot's ``cw``/``ccw`` makes.
"""

from __future__ import annotations

import math
import re

import gymnasium as gym
import numpy as np
import pytest

from gcs.depth.sim_truth import SimTruthBackend
from gcs.evaluation.runner import evaluate, fly
from gcs.evaluation.spec import EvalSpec
from gcs.pilot.heuristic import HeuristicPolicy
from gcs.pilot.pipeline import Frame, Pipeline
from gcs.pilot.reflex import KeepLast, Reflex, ReflexConfig, needs_metric, percentile_linear
from shared.camera import encode_jpeg
from shared.grid import ActionGrid
from shared.messages import CameraHeader, MoveCmd, RcCmd, encode
from shared.sim_env import extras

H, W = 96, 128
GRID = ActionGrid()


def _uniform() -> np.ndarray:
    return np.full(GRID.n_actions, 1.0 / GRID.n_actions)


def _depth(left_m: float, right_m: float) -> np.ndarray:
    """Left half of the view at ``left_m``, right half at ``right_m``."""
    d = np.full((H, W), right_m, np.float32)
    d[:, : W // 2] = left_m
    return d


def test_clearance_is_the_low_percentile_in_each_moves_direction() -> None:
    r = Reflex()
    c = r.clearances(_depth(0.5, 4.0)).reshape(7, 7)
    # Far-left columns look only at the near half, far-right only at the far one; the straight
    # column's window straddles both, and a 5th percentile reads the near side.
    assert np.allclose(c[:, 0], 0.5) and np.allclose(c[:, 6], 4.0) and np.allclose(c[:, 3], 0.5)
    # Unknown depth is near (never flown into); "no return" is far.
    d = np.full((H, W), np.nan, np.float32)
    assert r.clearances(d).max() == 0.0
    assert r.clearances(np.full((H, W), np.inf, np.float32)).min() > 100
    with pytest.raises(ValueError, match="H x W"):
        r.clearances(np.zeros((1, H, W)))


def test_the_fast_percentile_is_numpys_linear_one() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 20, 57, 400, 3072):
        x = (rng.random(n) * 5).astype(np.float32)
        for q in (0.0, 5.0, 50.0, 99.5, 100.0):
            assert percentile_linear(x, q) == pytest.approx(float(np.percentile(x, q)), rel=1e-6, abs=1e-7)


def test_a_clear_move_passes_a_blocked_one_is_vetoed_to_the_likeliest_clear_one() -> None:
    r = Reflex(ReflexConfig(guard_m=0.8))
    depth = _depth(0.5, 4.0)
    right = 3 * 7 + 6  # straight row, far right: clear
    assert r(right, _uniform(), depth).kind == "pass"
    probs = np.zeros(GRID.n_actions)
    probs[3 * 7 + 0] = 0.6  # the policy's favourite: far left, into the wall
    probs[2 * 7 + 5] = 0.3  # its next best is clear
    probs[3 * 7 + 6] = 0.1
    out = r(3 * 7 + 0, probs, depth)
    assert (out.kind, out.action, out.turn_deg) == ("veto", 2 * 7 + 5, 0)
    assert out.clearance_m == pytest.approx(4.0)
    assert r.counts == {"pass": 1, "veto": 1, "turn": 0, "forced": 0}


def test_boxed_in_it_turns_toward_the_clearer_side_keeps_that_side_then_forces_the_clearest_move() -> None:
    r = Reflex(ReflexConfig(guard_m=0.8, turn_deg=20, max_turns=3))
    boxed_right_clearer = _depth(0.3, 0.6)
    first = r(24, _uniform(), boxed_right_clearer)
    assert (first.kind, first.turn_deg, first.action) == ("turn", 20, 24)  # clockwise: to the right
    # Now the left reads clearer, but a turn in progress keeps its side (no dithering).
    assert r(24, _uniform(), _depth(0.6, 0.3)).turn_deg == 20
    assert r(24, _uniform(), _depth(0.6, 0.3)).turn_deg == 20
    forced = r(24, _uniform(), boxed_right_clearer)  # max_turns reached: fly the clearest move
    assert forced.kind == "forced" and forced.action % 7 in (5, 6)
    assert forced.clearance_m == pytest.approx(0.6)
    # A fresh escape picks its side again: the left this time.
    assert r(24, _uniform(), _depth(0.6, 0.3)).turn_deg == -20
    assert r(24, _uniform(), _depth(4.0, 4.0)).kind == "pass"  # clear again: the escape is over
    assert r(24, _uniform(), _depth(0.6, 0.3)).turn_deg == -20
    assert r.counts == {"pass": 1, "veto": 0, "turn": 5, "forced": 1}
    r.reset()
    assert r.counts == {"pass": 0, "veto": 0, "turn": 0, "forced": 0}


def test_settings_are_checked() -> None:
    for bad in ({"guard_m": 0}, {"turn_deg": 0}, {"max_turns": 0}, {"window_deg": 95}, {"percentile": 101}):
        with pytest.raises(ValueError):
            ReflexConfig(**bad)
    with pytest.raises(ValueError, match="unknown reflex setting"):
        ReflexConfig.from_dict({"guard": 1.0})
    assert ReflexConfig.from_dict({"guard_m": 1.0}).guard_m == 1.0


class _Relative:
    name, kind, span_min = "rel", "inverse", 0.05

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        return np.ones(rgb.shape[:2], np.float32)


class _Failing(_Relative):
    kind = "metric"

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        raise RuntimeError("no estimate")


def test_relative_depth_is_refused_and_a_failed_estimate_keeps_nothing() -> None:
    with pytest.raises(ValueError, match="reads metres"):
        needs_metric(_Relative(), "--depth student")
    with pytest.raises(ValueError, match="reads metres"):
        Pipeline(_Relative(), HeuristicPolicy(), reflex=Reflex())
    keep = KeepLast(_Failing())
    keep.last = np.zeros((2, 2))
    with pytest.raises(RuntimeError):
        keep.estimate(np.zeros((2, 2, 3), np.uint8))
    assert keep.last is None


class _Metric:
    """A metric backend whose estimate is the wall image (as the metric student's output would be)."""

    name, kind, span_min = "metric-fake", "metric", 0.05

    def __init__(self, depth: np.ndarray) -> None:
        self.depth = depth

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        return self.depth.copy()


def test_the_pilot_pipeline_applies_the_reflex_to_the_depth_its_view_came_from() -> None:
    depth = _depth(0.3, 0.6)
    jpeg = encode_jpeg(np.full((240, 320, 3), 90, np.uint8), 85)
    att = encode(CameraHeader(seq=7, stamp_ns=1, width=320, height=240))
    p = Pipeline(_Metric(depth), HeuristicPolicy(), reflex=Reflex())
    d = p.decide(Frame(jpeg, att, 0, 1))
    assert d is not None and d.reflex is not None
    expected = Reflex()(d.policy_action, d.probs, depth)
    assert d.reflex == expected and d.reflex.kind == "turn" and d.reflex.turn_deg == 20
    assert d.action == d.policy_action  # a turn does not fly the policy's move
    assert d.latency_ms["reflex"] >= 0
    # Without a reflex: no reflex field, the policy's move is the move.
    d2 = Pipeline(_Metric(depth), HeuristicPolicy()).decide(Frame(jpeg, att, 0, 2))
    assert d2 is not None and d2.reflex is None and d2.action == d2.policy_action


def test_turn_commands_are_a_lone_cw_or_ccw_and_a_yaw_only_rc() -> None:
    assert ActionGrid.turn_commands(20) == [MoveCmd(op="cw", deg=20)]
    assert ActionGrid.turn_commands(-20) == [MoveCmd(op="ccw", deg=20)]
    assert ActionGrid.turn_commands(0) == []
    rc = ActionGrid.turn_rc(-20, 0.5)
    assert isinstance(rc, RcCmd) and (rc.lr, rc.fb, rc.ud, rc.yaw, rc.ttl_ms) == (0, 0, 0, -40, 750)
    with pytest.raises(ValueError, match="> 100"):
        ActionGrid.turn_rc(90, 0.5)


@pytest.mark.parametrize("mode", ["step", "rc"])
def test_the_env_turns_in_place_and_counts_a_step(mode: str) -> None:
    env = gym.make("sim:MavNav-v0", arena="hallway", mode=mode, max_steps=50)
    try:
        _, info0 = env.reset(seed=0, options={"start_index": 0})
        x0, y0, _, yaw0 = info0["pose"]
        obs, _, term, trunc, info = extras(env).turn(20)
        x, y, _, yaw = info["pose"]
        turned = (yaw - yaw0 + 180) % 360 - 180
        if mode == "step":
            assert turned == pytest.approx(20, abs=1e-6) and (x, y) == pytest.approx((x0, y0))
        else:  # the dynamics: about the asked turn, little drift
            assert 10 < turned < 30 and math.hypot(x - x0, y - y0) < 0.1
        assert info["steps"] == 1 and info["step_m"] < 0.1 and not term and not trunc
        assert obs.shape == (1, 128, 128)
        # depth_m is the frame the observation came from (no new render).
        d = extras(env).depth_m()
        assert d.shape == (96, 128) and d.dtype == np.float32 and d.min() > 0
    finally:
        env.close()


def test_eval_with_the_reflex_counts_each_decision_and_flies_the_sim_truth_depth() -> None:
    spec = EvalSpec(arenas=[("hallway", "medium")], policies=["heuristic"], runs=2, cap_m=15.0, reflex=True)
    records, _ = evaluate(spec)
    assert len(records) == 2
    for rec in records:
        assert set(rec.reflex) == {"pass", "veto", "turn", "forced"}
        # One reflex decision per step: a move (pass, veto, forced) or a turn in place.
        assert sum(rec.reflex.values()) == rec.steps
    plain, _ = evaluate(EvalSpec(arenas=[("hallway", "medium")], policies=["heuristic"], runs=1, cap_m=15.0))
    assert plain[0].reflex == {}


def test_fly_refuses_a_reflex_without_its_depth() -> None:
    env = gym.make("sim:MavNav-v0", arena="hallway")
    try:
        with pytest.raises(ValueError, match="depth_of"):
            fly(env, HeuristicPolicy(), lambda e, o: o[0], seed=0, start_index=0, cap_m=5, max_steps=5,
                label={}, reflex=Reflex())  # fmt: skip
    finally:
        env.close()


def test_sim_truth_backend_is_metric() -> None:
    needs_metric(SimTruthBackend(), "--depth sim-truth")  # the reflex may read it


def _pole(z_m: float, x_m: float, width_m: float = 0.1, far_m: float = 6.0) -> np.ndarray:
    """A full-height pole ``width_m`` wide, its near face at z-depth ``z_m`` and its centre
    ``x_m`` right of the camera's axis, before a far wall: what a pinhole camera sees."""
    fx = (W / 2) / math.tan(math.radians(70.0 / 2))
    x = (np.arange(W) + 0.5 - W / 2) / fx * z_m  # each column's lateral offset at the pole's depth
    d = np.full((H, W), far_m, np.float32)
    d[:, np.abs(x - x_m) <= width_m / 2] = z_m
    return d


def test_the_body_corridor_sees_a_near_pole_beside_the_path_that_the_window_misses() -> None:
    """A pole 0.3 m ahead and 0.12 m right of the straight move: outside its +-11 degree window
    (6 cm either side there), inside a 0.2 m body's swept corridor."""
    straight = GRID.straight_action
    depth = _pole(0.3, 0.12)
    window = Reflex().clearances(depth)
    body = Reflex(ReflexConfig(body_radius_m=0.2)).clearances(depth)
    assert window[straight] == pytest.approx(6.0)
    assert body[straight] < 0.35  # the pole's distance along the move (its face, 0.3 m of z-depth)
    # The body never reads farther than the window alone: the corridor only adds near points.
    assert (body <= window + 1e-9).all()
    # Far from the path the corridor adds nothing: the same pole 1.5 m to the right, seen by the
    # far-right moves' windows only.
    far = _pole(3.0, 1.2)
    assert Reflex(ReflexConfig(body_radius_m=0.2)).clearances(far)[straight] == pytest.approx(6.0)
    # A few stray near pixels in a corridor do not block it (the same rank as the window's percentile).
    stray = np.full((H, W), 6.0, np.float32)
    stray[H // 2, W // 2] = 0.2
    assert Reflex(ReflexConfig(body_radius_m=0.2)).clearances(stray)[straight] > 5.0


def test_an_exit_guard_ends_a_turn_only_on_a_clearer_move() -> None:
    boxed, half = _depth(0.5, 0.5), _depth(0.5, 1.2)
    right = 3 * 7 + 6
    plain = Reflex(ReflexConfig(guard_m=1.0))
    strict = Reflex(ReflexConfig(guard_m=1.0, exit_guard_m=1.5))
    for r in (plain, strict):
        assert r(GRID.straight_action, _uniform(), boxed).kind == "turn"
    # 1.2 m to the right: clears the guard, not the exit guard.
    assert plain(right, _uniform(), half).kind == "pass"
    assert strict(right, _uniform(), half).kind == "turn"
    assert strict(right, _uniform(), _depth(0.5, 2.0)).kind == "pass"
    # Out of a turn the guard is the plain one again.
    assert strict(right, _uniform(), half).kind == "pass"


def test_reflex_settings_are_flags_refused_by_name() -> None:
    import argparse

    from gcs.pilot.reflex import add_reflex_args

    parser = argparse.ArgumentParser()
    add_reflex_args(parser)
    cfg = ReflexConfig.from_args(
        parser.parse_args(["--reflex-body-radius-m", "0.2", "--reflex-exit-guard-m", "1.5"])
    )
    assert cfg == ReflexConfig(body_radius_m=0.2, exit_guard_m=1.5)
    assert ReflexConfig.from_args(parser.parse_args([])) == ReflexConfig()
    # to_flags gives another command the same settings back.
    assert ReflexConfig.from_args(parser.parse_args(cfg.to_flags())) == cfg
    mem = ReflexConfig.from_args(parser.parse_args(["--reflex-memory-frames", "2"]))
    assert mem == ReflexConfig(memory_frames=2)
    assert ReflexConfig.from_args(parser.parse_args(mem.to_flags())) == mem
    for argv, msg in (
        (
            ["--reflex-exit-guard-m", "0.5"],
            f"--reflex-exit-guard-m 0.5: must be at least the guard ({ReflexConfig().guard_m} m)",
        ),
        (["--reflex-turn-deg", "0"], "--reflex-turn-deg 0: a turn must be 1..360 degrees"),
        (["--reflex-memory-frames", "-1"], "--reflex-memory-frames -1: must be 0 (off) .. 16 frames"),
        (["--reflex-memory-radius-m", "0"], "--reflex-memory-radius-m 0.0: must be a radius in (0, 5) m"),
    ):
        with pytest.raises(ValueError, match=re.escape(msg)):
            ReflexConfig.from_args(parser.parse_args(argv))


def test_memory_blocks_a_move_into_what_left_the_view_beside_the_body() -> None:
    """A thin pole 0.6 m ahead and 0.17 m to the left, outside the straight move's window: flown
    straight, it is 0.2 m ahead, beside the body and out of view; only the memory still sees it."""
    straight = GRID.straight_action
    ahead_left, clear = _pole(0.6, -0.17, width_m=0.04), np.full((H, W), 6.0, np.float32)
    for frames, expect in ((0, "pass"), (2, "veto")):
        r = Reflex(ReflexConfig(memory_frames=frames))
        assert r(straight, _uniform(), ahead_left).kind == "pass"
        r.flown()
        assert r.remembered == min(frames, 1)
        # The new frame shows nothing near.
        got = r(straight, _uniform(), clear)
        assert got.kind == expect
    # The veto turns right, away from it: only the two right-most columns pass it 0.2 m clear.
    assert got.action % 7 >= 5
    c = Reflex(ReflexConfig(memory_frames=2))
    c(straight, _uniform(), ahead_left)
    c.flown()
    mem = c.remembered_clearances((H, W)).reshape(7, 7)
    assert mem[3, 3] == pytest.approx(0.2, abs=0.01)  # the pole's distance along the move
    assert np.isinf(mem[:, 5:]).all() and np.isfinite(mem[:, :5]).all()
    # The window alone reads the new frame clear.
    assert c.clearances(clear)[straight] == pytest.approx(6.0)


def test_memory_forgets_what_it_did_not_see_flown() -> None:
    r = Reflex(ReflexConfig(memory_frames=3))
    d = _pole(0.5, -0.18)
    r(GRID.straight_action, _uniform(), d)
    r.flown()
    r(GRID.straight_action, _uniform(), d)
    r.flown()
    assert r.remembered == 2
    r(GRID.straight_action, _uniform(), d)  # decided, not reported flown (a refused move, a hold)
    r(GRID.straight_action, _uniform(), d)
    assert r.remembered == 0
    r.flown()
    r.flown()  # nothing pending: nothing more
    assert r.remembered == 1
    r.forget()
    assert r.remembered == 0 and len(r.remembered_points()) == 0
    r(GRID.straight_action, _uniform(), d)
    r.flown()
    r.reset()
    assert r.remembered == 0


@pytest.mark.parametrize("guard_m", [1.25, 50.0])
def test_memory_dead_reckoning_matches_the_simulators_next_frames(guard_m: float) -> None:
    """Moves (the shipped guard, which passes them here) and turns in place (a guard everything
    trips) flown in the simulator, step mode, true depth: the remembered points that are in view
    again land where the new frame measures the same walls (median error under 5 cm)."""
    env = gym.make("sim:MavNav-v0", arena="hallway", mode="step", max_steps=50)
    r = Reflex(ReflexConfig(guard_m=guard_m, memory_frames=2, max_turns=50), GRID)
    fx = (W / 2) / math.tan(math.radians(70.0 / 2))
    fy = (H / 2) / math.tan(math.radians(56.0 / 2))
    kinds = set()
    try:
        # 18 m of hallway ahead (start 0 faces a corner 1.7 m away).
        env.reset(seed=0, options={"pose": (2.05, 18.0, 1.0, 90.0)})
        checked = 0
        for action in (23, 24, 25, 17, 31, 22, 26):
            probs = np.zeros(GRID.n_actions)
            probs[action] = 1.0
            got = r(action, probs, extras(env).depth_m())
            kinds.add(got.kind)
            if got.turn_deg:
                _, _, term, _, _ = extras(env).turn(got.turn_deg)
            else:
                _, _, term, _, _ = env.step(got.action)
            assert not term
            r.flown()
            p = r.remembered_points()
            new = extras(env).depth_m()
            ok = p[:, 2] > 0.3
            u = np.floor(p[ok, 0] / p[ok, 2] * fx + W / 2).astype(int)
            v = np.floor(H / 2 - p[ok, 1] / p[ok, 2] * fy).astype(int)
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            z, measured = p[ok][inside, 2], new[v[inside], u[inside]]
            if len(z) > 500:
                checked += 1
                assert np.median(np.abs(z - measured)) < 0.05, (action, got)
        assert checked == 7
        assert kinds == ({"pass"} if guard_m < 2 else {"turn"})
    finally:
        env.close()


def test_the_memorys_bounds_drop_only_points_no_move_can_meet() -> None:
    """The reach and box that skip most remembered points change no clearance: the same flight
    with them switched off gives the same numbers and the same decisions."""
    rng = np.random.default_rng(3)
    fast, full = Reflex(ReflexConfig(memory_frames=4)), Reflex(ReflexConfig(memory_frames=4))
    full._reach, full._box = math.inf, (math.inf, math.inf)  # the bounds off
    for _ in range(60):
        d = rng.uniform(0.3, 3.0, (48, 64)).astype(np.float32)
        a, probs = int(rng.integers(GRID.n_actions)), rng.dirichlet(np.ones(GRID.n_actions))
        assert fast(a, probs, d) == full(a, probs, d)
        assert np.array_equal(fast.remembered_clearances(d.shape), full.remembered_clearances(d.shape))
        fast.flown()
        full.flown()
    assert fast.remembered == 4
