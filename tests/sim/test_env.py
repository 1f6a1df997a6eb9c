"""The Gymnasium env through the registry: both checkers, determinism, accounting, modes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from shared.grid import STRAIGHT_ACTION
from shared.reward import COLLISION_REWARD
from shared.view import METRIC_SPAN_MIN, depth_to_view, to_inverse
from sim.env import EstimatorError, MavNavEnv, Randomisation, correlated_noise
from tests.sim.conftest import PANEL_X, WALL_X, room_spec


def make(**kw: Any) -> MavNavEnv:
    env = gym.make("sim:MavNav-v0", **kw)
    return env.unwrapped  # type: ignore[return-value]


@pytest.fixture
def room_env() -> Any:
    env = make(arena=room_spec(), max_steps=50)
    try:
        yield env
    finally:
        env.close()


#: The student's fitted estimator error (gamma_mean and correlated noise included).
STUDENT_ERROR = str(Path(__file__).resolve().parents[2] / "models" / "student" / "error_model.json")


@pytest.mark.parametrize("rand", [None, STUDENT_ERROR])
def test_gymnasium_check_env(rand: str | None) -> None:
    env = make(arena="meta", max_steps=20, randomisation=rand)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.parametrize("rand", [None, STUDENT_ERROR])
def test_sb3_check_env(rand: str | None) -> None:
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = make(arena="hallway", max_steps=20, randomisation=rand)
    try:
        sb3_check(env, warn=True)
    finally:
        env.close()


def test_spaces_and_info() -> None:
    env = make(arena="testbed", density="low")
    try:
        obs, info = env.reset(seed=1)
        assert obs.shape == (1, 128, 128) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
        assert env.action_space == gym.spaces.Discrete(49)
        for key in ("step_m", "distance_m", "progress", "pose", "free_centre", "collided"):
            assert key in info
        assert set(info["progress"]) == {"max_reach_m", "area_m2"}
        assert len(info["pose"]) == 4
        rgb, depth = env.render_rgbd(320, 240)
        assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
        assert (
            depth.shape == (240, 320) and depth.dtype == np.float32 and 0.05 < depth.min() < depth.max() < 100
        )
        m = env.arena_map()
        assert (
            m.extent == (0.0, 30.0, 0.0, 30.0)
            and m.image().shape == (300, 300)
            and m.image().dtype == np.uint8
        )
    finally:
        env.close()


def rollout(env: MavNavEnv, seed: int, n: int) -> list[tuple[Any, ...]]:
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out: list[tuple[Any, ...]] = [(obs.tobytes(), info["pose"])]
    for _ in range(n):
        obs, r, term, trunc, info = env.step(int(rng.integers(49)))
        out.append((obs.tobytes(), r, term, trunc, info["pose"], info["distance_m"]))
        if term or trunc:
            obs, info = env.reset()
            out.append((obs.tobytes(), info["pose"]))
    return out


@pytest.mark.parametrize(
    ("arena", "rand"), [("meta", "train"), ("testbed", "train"), ("meta", STUDENT_ERROR)]
)
def test_same_seed_same_rollout(arena: str, rand: str) -> None:
    kw = {"arena": arena, "max_steps": 25, "randomisation": rand}
    a, b = make(**kw), make(**kw)
    try:
        ra, rb = rollout(a, 7, 60), rollout(b, 7, 60)
        assert ra == rb
        assert rollout(a, 8, 10) != ra[:11]
    finally:
        a.close()
        b.close()


def test_meta_draws_new_layouts_and_fixed_starts_repeat() -> None:
    env = make(arena="meta")
    try:
        env.reset(seed=1)
        first = env.spec_arena.to_json()
        env.reset()
        assert env.spec_arena.to_json() != first
        env.reset(seed=1)
        assert env.spec_arena.to_json() == first
        p3 = env.reset(seed=1, options={"start_index": 3})[1]["pose"]
        assert env.reset(seed=5, options={"layout_seed": env.layout_seed, "start_index": 3})[1]["pose"] == p3
        assert env.reset(seed=1, options={"start_index": 4})[1]["pose"] != p3
    finally:
        env.close()


def test_meta_generator_settings_reach_every_new_layout() -> None:
    from sim.arenas import MetaConfig, build_arena

    env = make(arena="meta", meta={"corridor_p": 0.5})
    try:
        for seed in (1, 2):
            env.reset(seed=seed)
            want = build_arena("meta", seed=env.layout_seed, meta=MetaConfig(corridor_p=0.5))
            assert env.spec_arena.to_json() == want.to_json() and "corridors" in env.spec_arena.notes
    finally:
        env.close()
    with pytest.raises(ValueError, match="unknown meta arena keys"):
        make(arena="meta", meta={"corridors": 1})


def test_held_out_arena_keeps_its_world_on_reset() -> None:
    env = make(arena="hallway")
    try:
        env.reset(seed=0)
        bodies = list(env.world.bodies)
        poses = {env.reset(options={"start_index": i})[1]["pose"] for i in range(5)}
        assert env.world.bodies == bodies  # moved the vehicle, did not rebuild
        assert len(poses) == 5
        assert (
            env.reset(options={"start_index": 2})[1]["pose"]
            == env.reset(options={"start_index": 2})[1]["pose"]
        )
    finally:
        env.close()


def test_distance_and_progress_accounting(room_env: MavNavEnv) -> None:
    room_env.reset(seed=0, options={"pose": (1.05, 7.0, 1.0, 0.0)})
    for k in range(1, 6):
        _, r, term, trunc, info = room_env.step(STRAIGHT_ACTION)
        assert not term and not trunc and r >= 0
        assert info["step_m"] == pytest.approx(0.4)
        assert info["distance_m"] == pytest.approx(0.4 * k)
    assert info["progress"]["max_reach_m"] == pytest.approx(2.0)
    assert info["pose"][0] == pytest.approx(3.05) and info["pose"][1] == pytest.approx(7.0)
    assert info["progress"]["area_m2"] == 3.0  # cells x = 1, 2, 3 at y = 7
    # Turning in place adds no distance; the turn is clockwise for a column right of centre.
    _, _, _, _, info = room_env.step(3 * 7 + 6)  # middle row, rightmost column: turn right, level
    assert info["pose"][3] == pytest.approx(round(3 * 70 / 10.5), abs=1e-6)
    assert info["step_m"] == pytest.approx(0.4)


def test_collision_terminates_with_the_penalty(room_env: MavNavEnv) -> None:
    room_env.reset(seed=0, options={"pose": (WALL_X - 0.55, 7.0, 1.0, 0.0)})
    _, r, term, trunc, info = room_env.step(STRAIGHT_ACTION)
    assert not term
    _, r, term, trunc, info = room_env.step(STRAIGHT_ACTION)
    assert term and not trunc and r == COLLISION_REWARD and info["collided"]
    assert info["distance_m"] < 0.8 and room_env.account.collided


def test_thin_panel_at_full_step_terminates(room_env: MavNavEnv) -> None:
    grow = room_env.vcfg.grow_m[0]
    room_env.reset(seed=0, options={"pose": (PANEL_X - grow - 0.02, 2.0, 1.0, 0.0)})
    _, r, term, _, info = room_env.step(STRAIGHT_ACTION)
    assert term and r == COLLISION_REWARD and info["pose"][0] < PANEL_X


def test_step_and_distance_caps_truncate() -> None:
    env = make(arena=room_spec(), max_steps=3)
    try:
        env.reset(seed=0, options={"pose": (1.0, 7.0, 1.0, 0.0)})
        flags = [env.step(STRAIGHT_ACTION)[2:4] for _ in range(3)]
        assert flags == [(False, False), (False, False), (False, True)]
    finally:
        env.close()
    env = make(arena=room_spec(), cap_m=1.0)
    try:
        env.reset(seed=0, options={"pose": (1.0, 7.0, 1.0, 0.0)})
        flags = [env.step(STRAIGHT_ACTION)[2:4] for _ in range(3)]
        assert flags == [(False, False), (False, False), (False, True)]
    finally:
        env.close()


def test_climb_is_clipped_to_the_height_envelope(room_env: MavNavEnv) -> None:
    room_env.reset(seed=0, options={"pose": (1.0, 7.0, 2.75, 0.0)})
    _, _, term, _, info = room_env.step(3)  # top row: climb
    assert not term and info["pose"][2] == pytest.approx(room_env.vcfg.max_height_m)


def test_rc_mode_moves_with_lags() -> None:
    env = make(arena=room_spec(), mode="rc")
    try:
        env.reset(seed=0, options={"pose": (1.0, 7.0, 1.0, 0.0)})
        _, _, _, _, info = env.step(STRAIGHT_ACTION)
        first = info["step_m"]
        _, _, _, _, info = env.step(STRAIGHT_ACTION)
        # The lag makes the first period short of a full step; the second comes closer.
        assert 0.1 < first < info["step_m"] <= 0.4 + 1e-6
    finally:
        env.close()


def test_rgb_observation() -> None:
    env = make(arena="warehouse", obs="rgb")
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (3, 128, 128) and obs.dtype == np.uint8 and obs.std() > 5
    finally:
        env.close()


def test_reward_uses_clean_depth_not_the_noised_view() -> None:
    noisy = Randomisation.coerce(
        {"depth_noise_std": 0.2, "pixel_dropout": 0.1, "estimator": {"blur_px": 1.0, "gamma_std": 0.3}}
    )
    a = make(arena="testbed", randomisation=noisy)
    b = make(arena="testbed")
    try:
        oa, _ = a.reset(seed=3)
        ob, _ = b.reset(seed=3)
        assert not np.array_equal(oa, ob)
        for act in (24, 10, 30, 24):
            ra, rb = a.step(act)[1], b.step(act)[1]
            assert ra == rb
    finally:
        a.close()
        b.close()


def test_randomisation_settings_coerce() -> None:
    assert Randomisation.coerce(None) == Randomisation()
    assert Randomisation.coerce("train").appearance
    with pytest.raises(ValueError, match="unknown randomisation settings"):
        Randomisation.coerce({"depth_noise": 0.1})
    # A preset as the base, with the student's fitted estimator error from its file.
    mixed = Randomisation.coerce({"base": "train", "estimator": STUDENT_ERROR, "pixel_dropout": 0.0})
    train = Randomisation.preset("train")
    assert mixed.appearance and mixed.camera_pitch_std_deg == train.camera_pitch_std_deg
    assert mixed.pixel_dropout == 0.0 and mixed.estimator == Randomisation.coerce(STUDENT_ERROR).estimator
    assert mixed.estimator != train.estimator
    with pytest.raises(ValueError, match="not found"):
        Randomisation.coerce({"base": "train", "estimator": "no/such/error_model.json"})
    r = Randomisation.coerce({"action_latency_steps": 1})
    env = make(arena=room_spec(), randomisation=r)
    try:
        env.reset(seed=0, options={"pose": (1.0, 7.0, 1.0, 0.0)})
        # The first action executed is the queued straight one, not the requested turn.
        info = env.step(3 * 7 + 6)[4]
        assert info["pose"][3] == pytest.approx(0.0) and math.isclose(info["step_m"], 0.4)
    finally:
        env.close()


def _ramp_depth() -> np.ndarray:
    """A 128x96 render-sized depth: a floor-like ramp 0.8..12 m plus a near box, a wide span."""
    d = np.repeat(np.geomspace(12.0, 0.8, 96, dtype=np.float32)[:, None], 128, axis=1)
    d[30:60, 40:70] = 1.5
    return d


def _view_with(env: MavNavEnv, est: EstimatorError, depth: np.ndarray, seed: int) -> np.ndarray:
    env.rand = Randomisation(estimator=est)
    env.reset(seed=seed)
    return env._depth_view(depth)


def test_new_estimator_fields_default_to_off() -> None:
    e = EstimatorError()
    assert (e.gamma_mean, e.noise_std, e.noise_corr_px) == (0.0, 0.0, 0.0) and not e.active
    # The training preset (and so the running training) is unchanged by the new fields.
    train = Randomisation.preset("train").estimator
    assert (train.gamma_mean, train.noise_std) == (0.0, 0.0)
    assert EstimatorError(gamma_mean=0.2).active and EstimatorError(noise_std=0.01).active


def test_a_config_changes_a_few_settings_of_a_fitted_error_model_by_name(tmp_path: Path) -> None:
    fitted = Path("models/student/metric_error_model.json")
    r = Randomisation.coerce(
        {"base": "train", "estimator": {"base": str(fitted), "temporal_frac": 0.5, "temporal_rho": 0.9}}
    )
    plain = Randomisation.coerce({"base": "train", "estimator": str(fitted)})
    assert plain.estimator is not None and r.estimator is not None
    assert r.estimator == EstimatorError(
        **{**plain.estimator.__dict__, "temporal_frac": 0.5, "temporal_rho": 0.9}
    )
    assert r.estimator.output == "metric" and r.estimator.scale_std == plain.estimator.scale_std
    with pytest.raises(ValueError, match="unknown estimator settings"):
        Randomisation.coerce({"estimator": {"base": str(fitted), "temporal_frak": 0.5}})
    with pytest.raises(ValueError, match="not found"):
        Randomisation.coerce({"estimator": {"base": str(tmp_path / "none.json"), "temporal_frac": 0.5}})
    empty = tmp_path / "empty.json"
    empty.write_text("{}")
    with pytest.raises(ValueError, match="has no estimator"):
        Randomisation.coerce({"estimator": str(empty)})


def test_student_error_model_file_carries_gamma_mean_and_noise() -> None:
    est = Randomisation.coerce(STUDENT_ERROR).estimator
    assert est.gamma_mean == pytest.approx(0.2)
    assert est.noise_std == pytest.approx(0.033, abs=0.002) and est.noise_corr_px == pytest.approx(24.5)
    assert est.blur_px == 3.0


def test_gamma_mean_raises_inverse_depth_to_that_power(room_env: MavNavEnv) -> None:
    depth = _ramp_depth()
    view = _view_with(room_env, EstimatorError(gamma_mean=0.2), depth, seed=0)
    want = depth_to_view(to_inverse(depth, "metric") ** np.exp(0.2), kind="inverse", span_min=METRIC_SPAN_MIN)
    np.testing.assert_allclose(view, want, atol=1e-5)
    plain = _view_with(room_env, EstimatorError(), depth, seed=0)
    # gamma > 1 stretches the near range and squeezes the far: mid-range pixels get darker.
    assert float(np.mean(view - plain)) < -0.01
    # With a spread too, each frame draws its own exponent around exp(gamma_mean).
    assert not np.array_equal(
        _view_with(room_env, EstimatorError(gamma_mean=0.2, gamma_std=0.1), depth, 0), view
    )


def test_residual_noise_has_the_fitted_std_and_correlation(room_env: MavNavEnv) -> None:
    depth = _ramp_depth()
    plain = _view_with(room_env, EstimatorError(), depth, seed=0)
    inside = (plain > 0.05) & (plain < 0.95)  # away from the view's clip at 0 and 1
    stats = {}
    for corr in (0.0, 24.5):
        sd, rough = [], []
        for seed in range(12):
            e = EstimatorError(noise_std=0.033, noise_corr_px=corr)
            diff = _view_with(room_env, e, depth, seed) - plain
            sd.append(float(diff[inside].std()))
            # Roughness: the step between horizontal neighbours against the noise itself.
            rough.append(float(np.diff(diff, axis=1)[inside[:, 1:] & inside[:, :-1]].std()) / sd[-1])
        stats[corr] = (float(np.mean(sd)), float(np.mean(rough)))
    # In units of the view's 0..1 range (the percentiles move a little with the noise).
    assert stats[24.5][0] == pytest.approx(0.033, rel=0.15)
    # White noise at the render size: the squash to the 128x128 view averages some of it away.
    assert 0.6 * 0.033 < stats[0.0][0] < 0.033
    assert stats[24.5][1] < 0.2 < 1.0 < stats[0.0][1]
    # Same seed, same noise; another seed, other noise.
    e = EstimatorError(noise_std=0.033, noise_corr_px=24.5)
    assert np.array_equal(_view_with(room_env, e, depth, 5), _view_with(room_env, e, depth, 5))
    assert not np.array_equal(_view_with(room_env, e, depth, 5), _view_with(room_env, e, depth, 6))


def test_correlated_noise_field() -> None:
    rng = np.random.default_rng(0)
    for corr in (0.0, 6.0, 24.5):
        a = np.stack([correlated_noise(rng, 96, 128, corr) for _ in range(150)])
        assert a.shape == (150, 96, 128) and a.dtype == np.float32
        assert float(a.std()) == pytest.approx(1.0, abs=0.06)
        for axis in (1, 2):
            n = a.shape[axis]
            rho = [
                float((np.take(a, range(n - k), axis=axis) * np.take(a, range(k, n), axis=axis)).mean())
                for k in range(1, n // 2)
            ]
            # The first lag where the autocorrelation is below 1/e (1 for white noise).
            first = 1 + next(k for k, r in enumerate(rho) if r < 1 / np.e)
            assert first == pytest.approx(max(corr, 1.0), abs=max(2.0, 0.12 * corr)), (corr, axis)


def test_estimator_noise_keeps_the_rollout_seeded_and_differs_from_none() -> None:
    est = {"blur_px": 1.0, "gamma_std": 0.1, "gamma_mean": 0.2, "noise_std": 0.033, "noise_corr_px": 24.5}
    a = make(arena="testbed", max_steps=25, randomisation={"estimator": est})
    b = make(arena="testbed", max_steps=25, randomisation={"estimator": {"blur_px": 1.0, "gamma_std": 0.1}})
    try:
        ra, rb = rollout(a, 4, 20), rollout(b, 4, 20)
        assert ra == rollout(a, 4, 20)
        assert [x[0] for x in ra] != [x[0] for x in rb]  # the views differ
        # Rewards and motion do not (until an auto-reset: the noise draws move the start pose's).
        assert ra[0][1] == rb[0][1] and ra[1][1:] == rb[1][1:]
    finally:
        a.close()
        b.close()


def test_slow_draws_persist_a_share_of_their_variance_and_restart_each_episode() -> None:
    from sim.env import SlowDraws

    # frac 0: plain standard normals, the same stream as before temporal draws existed.
    a, b = np.random.default_rng(4), np.random.default_rng(4)
    plain = SlowDraws()
    for _ in range(3):
        np.testing.assert_array_equal(plain.normal(a, "x", (5,)), b.standard_normal((5,), dtype=np.float32))
    frac, rho = 0.33, 0.96
    slow = SlowDraws(frac, rho)
    rng = np.random.default_rng(0)
    x = np.stack([slow.normal(rng, "noise", (400,)) for _ in range(600)])  # 600 frames of 400 pixels
    assert float(x.std()) == pytest.approx(1.0, abs=0.05)

    def lag(k: int) -> float:
        return float((x[:-k] * x[k:]).mean())

    assert lag(1) == pytest.approx(frac * rho, abs=0.05)
    assert lag(10) == pytest.approx(frac * rho**10, abs=0.05)
    # Each quantity has its own slow part; a reset (a new episode) draws it afresh.
    before = slow.normal(rng, "noise", (400,))
    slow.reset()
    after = slow.normal(rng, "noise", (400,))
    assert abs(float((before * after).mean())) < 0.15
    with pytest.raises(ValueError, match="temporal_rho in"):
        EstimatorError(temporal_frac=0.3, temporal_rho=1.0)


def test_a_temporal_error_model_makes_the_view_error_persist_from_frame_to_frame(room_env: MavNavEnv) -> None:
    depth = _ramp_depth()
    plain = _view_with(room_env, EstimatorError(), depth, seed=0)
    corr = {}
    for frac in (0.0, 0.5):
        e = EstimatorError(
            noise_std=0.05, noise_corr_px=12.0, scale_std=0.1, temporal_frac=frac, temporal_rho=0.9
        )
        room_env.rand = Randomisation(estimator=e)
        room_env.reset(seed=1)
        errs = np.stack([room_env._depth_view(depth) - plain for _ in range(60)])
        errs -= errs.mean(axis=0)
        corr[frac] = float(
            (errs[:-1] * errs[1:]).sum() / np.sqrt((errs[:-1] ** 2).sum() * (errs[1:] ** 2).sum())
        )
    assert abs(corr[0.0]) < 0.15  # drawn afresh every frame
    assert corr[0.5] > 0.3  # about frac * rho = 0.45


#: The metric student's fitted estimator error (output "metric": views from the estimate in metres).
METRIC_ERROR = str(Path(__file__).resolve().parents[2] / "models" / "student" / "metric_error_model.json")


def test_a_metric_error_model_makes_views_from_metres_in_the_envs_own_contract() -> None:
    from shared.view import FAR_REF_CONTRACT, metres_from_inverse

    env = make(arena=room_spec(), max_steps=50, view_version=2)
    try:
        near = _ramp_depth() * 0.3  # 3.6 m at most: version 2's far reference counts here
        biased = EstimatorError(output="metric", scale_mean=math.log(2.0))
        assert biased.active
        view = _view_with(env, biased, near, seed=0)
        # Inverse depth doubled: every point at half its distance, the view made as from metres.
        want = depth_to_view(
            metres_from_inverse(2.0 * to_inverse(near, "metric")),
            "metric",
            METRIC_SPAN_MIN,
            contract=FAR_REF_CONTRACT,
        )
        np.testing.assert_array_equal(view, want)
        # The scale is seen: version 1 would normalise it away, version 2 shows the nearer frame.
        truth = depth_to_view(near, "metric", METRIC_SPAN_MIN, contract=FAR_REF_CONTRACT)
        assert float(np.mean(view)) > float(np.mean(truth)) + 0.01  # near is bright
        # A shift's mean is in units of the frame's median inverse depth.
        shifted = _view_with(env, EstimatorError(output="metric", shift_mean=0.5), near, seed=0)
        inv = to_inverse(near, "metric")
        want = depth_to_view(
            metres_from_inverse(inv + 0.5 * float(np.median(inv))),
            "metric",
            METRIC_SPAN_MIN,
            contract=FAR_REF_CONTRACT,
        )
        np.testing.assert_allclose(shifted, want, atol=1e-6)
    finally:
        env.close()
    with pytest.raises(ValueError, match="output must be 'inverse' or 'metric'"):
        EstimatorError(output="relative")


def test_version_2_trains_on_the_metric_students_error_model_and_refuses_a_relative_one() -> None:
    est = Randomisation.coerce(METRIC_ERROR).estimator
    assert est.output == "metric" and est.scale_std > 0 and est.active
    env = make(
        arena="hallway",
        max_steps=20,
        view_version=2,
        randomisation={"base": "train", "estimator": METRIC_ERROR},
    )
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (1, 128, 128) and obs.dtype == np.uint8
        for _ in range(5):
            obs, *_ = env.step(STRAIGHT_ACTION)
        assert env.policy_settings().view.version == 2
    finally:
        env.close()
    with pytest.raises(ValueError, match='output "metric"'):
        make(arena="hallway", view_version=2, randomisation={"estimator": STUDENT_ERROR})
