"""Training and evaluation on estimated depth see the pilot's view; DAgger makes a flyable policy.

Real parts: the registry's ``sim:MavNav-v0`` (pybullet), the shipped student depth network and
policy, the pilot's own :class:`gcs.pilot.pipeline.Pipeline`.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from gcs.depth import make_backend
from gcs.evaluation.runner import backend_view
from gcs.pilot.pipeline import Frame, Pipeline
from gcs.policy.files import load_policy
from gcs.train.dagger import DaggerConfig, run_dagger
from gcs.train.estimated import EstimatedDepthEnv, PilotView
from shared.camera import encode_jpeg
from tests.conftest import REPO

POLICY = REPO / "models" / "policy" / "dppo.pt"


@pytest.fixture(scope="module")
def student() -> object:
    return make_backend("student", threads=1)


@pytest.fixture()
def env() -> Iterator[gym.Env[Any, Any]]:
    e = gym.make("sim:MavNav-v0", arena="hallway", seed=0, obs="depth", max_steps=50)
    yield e
    e.close()


class _Still:
    name = "still"

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        return 0, np.full(49, 1 / 49, np.float32)


def test_pilot_view_equals_the_pilots_view_of_the_same_frame(env: gym.Env[Any, Any], student: object) -> None:
    env.reset(seed=0, options={"start_index": 1})
    rgb, _ = env.unwrapped.render_rgbd(320, 240)  # type: ignore[attr-defined]
    pilot = Pipeline(student, _Still())  # type: ignore[arg-type]
    decided = pilot.decide(Frame(encode_jpeg(rgb, 85), None, 0, 1))
    assert decided is not None
    ours = PilotView(student)(rgb)  # type: ignore[arg-type]
    assert ours.dtype == np.uint8 and ours.shape == (128, 128)
    np.testing.assert_array_equal(ours, decided.view_u8)
    # The JPEG is part of what the pilot sees: without it the view differs.
    raw = PilotView(student, jpeg_quality=None)(rgb)  # type: ignore[arg-type]
    assert not np.array_equal(raw, ours)


def test_wrapper_observes_the_pilot_view_and_keeps_the_truth(env: gym.Env[Any, Any], student: object) -> None:
    truth_env = gym.make("sim:MavNav-v0", arena="hallway", seed=0, obs="depth", max_steps=50)
    try:
        wrapped = EstimatedDepthEnv(env, PilotView(student))  # type: ignore[arg-type]
        obs, info = wrapped.reset(seed=0, options={"start_index": 1})
        t_obs, _ = truth_env.reset(seed=0, options={"start_index": 1})
        assert obs.shape == (1, 128, 128) and obs.dtype == np.uint8
        assert wrapped.observation_space.contains(obs)
        np.testing.assert_array_equal(info["truth_obs"], t_obs)
        rgb, _ = env.unwrapped.render_rgbd(320, 240)  # type: ignore[attr-defined]
        np.testing.assert_array_equal(obs[0], PilotView(student)(rgb))  # type: ignore[arg-type]
        obs2, _, _, _, info2 = wrapped.step(24)
        t2, *_ = truth_env.step(24)
        np.testing.assert_array_equal(info2["truth_obs"], t2)
        assert not np.array_equal(obs2, obs)
    finally:
        truth_env.close()


def test_eval_backend_view_is_the_pilot_view(env: gym.Env[Any, Any], student: object) -> None:
    obs, _ = env.reset(seed=0, options={"start_index": 2})
    view = backend_view(student, (320, 240))(env, obs)
    rgb, _ = env.unwrapped.render_rgbd(320, 240)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(view, PilotView(student)(rgb))  # type: ignore[arg-type]


def test_pilot_view_refuses_a_bad_quality(student: object) -> None:
    with pytest.raises(ValueError, match="jpeg_quality"):
        PilotView(student, jpeg_quality=0)  # type: ignore[arg-type]


def test_dagger_config_refuses_bad_settings() -> None:
    with pytest.raises(ValueError, match="unknown DAgger config keys"):
        DaggerConfig.from_dict({"iterationz": 2})
    with pytest.raises(ValueError, match="sim-truth"):
        DaggerConfig(depth="sim-truth").validate()
    with pytest.raises(ValueError, match="beta0"):
        DaggerConfig(beta0=1.5).validate()
    assert DaggerConfig.from_dict({"frame_size": [160, 120]}).frame_size == (160, 120)


def test_dagger_run_makes_a_policy_that_flies_with_the_teachers_contract(tmp_path: Path) -> None:
    cfg = DaggerConfig(
        teacher=str(POLICY),
        iterations=2,
        steps_per_iter=48,
        workers=1,
        epochs=1,
        batch_size=16,
        max_episode_steps=20,
        frame_size=(160, 120),
        torch_threads=1,
        learning_rate=1e-3,
    )
    final = run_dagger(cfg, tmp_path)
    teacher = load_policy(POLICY)
    pol = load_policy(final, expected_contract=teacher.contract)
    assert pol.meta["made_by"] == "gcs dagger" and pol.meta["iteration"] == 2
    assert pol.meta["samples"] == 96
    # It was fitted: the weights moved away from the teacher's.
    moved = max(
        float((a - b).abs().max())
        for a, b in zip(pol.net.state_dict().values(), teacher.net.state_dict().values(), strict=True)
    )
    assert moved > 0
    lines = [json.loads(x) for x in (tmp_path / "iterations.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in lines] == [1, 2]
    assert lines[0]["beta"] == cfg.beta0 and lines[1]["beta"] == 0.0
    assert lines[1]["samples"] == 96 and lines[0]["new_steps"] == 48
    assert (tmp_path / "policy_iter1.pt").is_file()
    data = np.load(tmp_path / "data_iter2.npz")
    assert data["views"].shape == (48, 128, 128) and data["probs"].shape == (48, 49)
    np.testing.assert_allclose(data["probs"].sum(axis=1), 1.0, atol=1e-4)
    action, probs = pol.act(np.zeros((128, 128), np.uint8))
    assert 0 <= action < 49 and abs(float(probs.sum()) - 1) < 1e-4
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["steps_per_iter"] == 48 and saved["frame_size"] == [160, 120]


def test_dagger_equivariant_fit_on_earlier_data_is_symmetric_and_sharpens_targets(tmp_path: Path) -> None:
    from gcs.policy.files import _mirror_index
    from gcs.train.dagger import sharpen

    p = np.array([[0.5, 0.3, 0.2] + [0.0] * 46], np.float32)
    np.testing.assert_array_equal(sharpen(p, 0.0)[0, :3], [1.0, 0.0, 0.0])
    assert sharpen(p, 1.0) is p
    half = sharpen(p, 0.5)[0]
    assert half[0] > p[0, 0] and abs(float(half.sum()) - 1) < 1e-5
    # Earlier labelled samples (random views, the teacher's labels are made up: one-hot left turns).
    rng = np.random.default_rng(0)
    views = rng.integers(0, 255, (40, 128, 128), dtype=np.uint8)
    probs = np.full((40, 49), 1e-3, np.float32)
    probs[:, 3] = 1.0
    probs /= probs.sum(1, keepdims=True)
    np.savez(tmp_path / "data_iter1.npz", views=views, probs=probs, values=np.zeros(40, np.float32))
    with pytest.raises(ValueError, match="fit_first"):
        DaggerConfig(iterations=0).validate()
    cfg = DaggerConfig(
        teacher=str(POLICY),
        iterations=0,
        data=str(tmp_path),
        fit_first=True,
        equivariant=True,
        target_temperature=0.0,
        epochs=1,
        batch_size=16,
        torch_threads=1,
    )
    final = run_dagger(cfg, tmp_path / "run")
    pol = load_policy(final)
    assert pol.mirror_average and pol.meta["equivariant"] and pol.meta["iteration"] == 0
    assert pol.meta["samples"] == 40
    # Symmetric by construction: pi(flip x)[mirror a] == pi(x)[a] up to float error.
    mirror = _mirror_index().numpy()
    worst = 0.0
    for v in views[:8]:
        _, a = pol.act(v)
        _, b = pol.act(np.ascontiguousarray(v[:, ::-1]))
        worst = max(worst, float(np.abs(b[mirror] - a).max()))
    assert worst <= 1e-4, worst
    rec = json.loads((tmp_path / "run" / "iterations.jsonl").read_text())
    assert rec["iteration"] == 0 and rec["samples"] == 40
    with pytest.raises(FileNotFoundError, match="data_iter"):
        DaggerConfig(data=str(tmp_path / "run"), fit_first=True).data_files()


def test_dagger_cli_refuses_bad_input_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "dagger", "--out", str(tmp_path), "--teacher", "/nope.pt"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "policy file not found: /nope.pt" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "dagger", "--out", str(tmp_path), "--frame-size", "320by240"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "expected a size WxH such as 320x240" in r.stderr


def test_training_envs_observe_the_pilot_view_when_an_estimator_is_set() -> None:
    from gcs.train.envs import EnvFactory
    from gcs.train.estimated import check_estimator_spec

    spec = {"depth": "student", "engine": "torch", "frame_size": [160, 120]}
    env = EnvFactory("sim:MavNav-v0", {"arena": "hallway", "max_steps": 20}, spec)()
    try:
        obs, info = env.reset(seed=0, options={"start_index": 1})
        assert obs.shape == (1, 128, 128) and "truth_obs" in info
        rgb, _ = env.unwrapped.render_rgbd(160, 120)  # type: ignore[attr-defined]
        pv = PilotView(make_backend("student", threads=1), (160, 120), 85)
        np.testing.assert_array_equal(obs[0], pv(rgb))
    finally:
        env.close()
    assert check_estimator_spec({})["frame_size"] == [320, 240]
    for bad, says in (
        ({"depth": "sim-truth"}, "estimator depth"),
        ({"frame_size": [320]}, "frame_size"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"colour": 1}, "unknown estimator keys"),
    ):
        with pytest.raises(ValueError, match=says):
            check_estimator_spec(bad)


def test_train_config_refuses_an_estimator_it_cannot_run() -> None:
    from gcs.train.config import TrainConfig

    with pytest.raises(ValueError, match="obs 'depth'"):
        TrainConfig.from_dict({"obs": "rgb", "estimator": {}})
    # Remote workers ship camera JPEGs and the trainer estimates: a JPEG is needed then.
    assert TrainConfig.from_dict({"remote_workers": 2, "estimator": {}}).estimator == {}
    from gcs.train.estimated import remote_estimator

    with pytest.raises(ValueError, match=r"jpeg_quality must be 1\.\.100"):
        remote_estimator({"jpeg_quality": None})
    assert TrainConfig.from_dict({"estimator": {"depth": "student"}}).estimator == {"depth": "student"}


def test_ppo_trains_on_the_pilot_view(tmp_path: Path) -> None:
    from gcs.train.config import TrainConfig
    from gcs.train.trainer import train

    cfg = TrainConfig(
        env_kwargs={"arena": "hallway", "max_steps": 20},
        workers=1,
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        total_steps=64,
        checkpoint_every=64,
        target_kl=None,
        estimator={"depth": "student", "engine": "torch", "frame_size": [160, 120]},
    )
    res = train(cfg, tmp_path, progress=False, in_process=True)
    assert res.steps >= 64 and res.policy is not None and res.policy.is_file()
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["estimator"]["depth"] == "student"
