"""Rollout collection: the pipelined path stores exactly what SB3's batched path would.

Real spawned workers on the toy env (tests/gcs/test_train_env.py). Each rollout is checked
against the env itself: replaying an env's stored actions from its seed gives back its stored
observations and rewards, so no step of one half of the envs is ever filed under the other half
or under the wrong time; and each stored log-probability and value is the policy's own for the
stored observation and action.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from gcs.train.config import TrainConfig
from gcs.train.envs import SplitSubprocVecEnv, make_local_vec_env
from gcs.train.trainer import LearnerPPO, _split_env, build_model, train
from gcs.train.wrappers import ScaledRewardMonitor
from tests.gcs.test_train_env import ENV_ID

MAX_STEPS = 9  # short episodes: a rollout crosses several resets and time limits
N_STEPS = 24


class StopAt(BaseCallback):
    """Stops the rollout after ``at`` steps (``None``: never); counts the steps it saw."""

    def __init__(self, at: int | None = None) -> None:
        super().__init__()
        self.at = at
        self.seen = 0

    def _on_step(self) -> bool:
        self.seen += 1
        return self.at is None or self.seen < self.at


def _model(n_envs: int, collect: str, seed: int = 3) -> tuple[LearnerPPO, ScaledRewardMonitor]:
    cfg = TrainConfig(
        env_id=ENV_ID,
        env_kwargs={"max_steps": MAX_STEPS},
        workers=n_envs,
        n_steps=N_STEPS,
        batch_size=N_STEPS * n_envs,
        seed=seed,
        collect=collect,  # type: ignore[arg-type]
    )
    venv = make_local_vec_env(cfg.env_id, cfg.env_make_kwargs(), n_envs)
    monitor = ScaledRewardMonitor(venv, cfg.reward_scale)
    model = build_model(cfg, monitor)
    assert isinstance(model, LearnerPPO)
    model.pipeline = collect == "pipelined"
    return model, monitor


def _collect(model: LearnerPPO, callback: BaseCallback) -> bool:
    _, cb = model._setup_learn(N_STEPS * model.n_envs, callback)
    cb.on_training_start(locals(), globals())
    return model.collect_rollouts(model.env, cb, model.rollout_buffer, N_STEPS)  # type: ignore[arg-type]


@pytest.mark.parametrize(("collect", "n_envs"), [("pipelined", 2), ("batched", 2), ("pipelined", 3)])
def test_each_env_stores_its_own_steps_in_order(collect: str, n_envs: int) -> None:
    model, monitor = _model(n_envs, collect)
    try:
        # The learner sees the monitor itself (SB3 wraps nothing around it), so the split path runs.
        assert model.env is not None and _split_env(model.env) is not None
        assert model.pipeline == (collect == "pipelined")
        assert _collect(model, StopAt()) is True
        buf = model.rollout_buffer
        assert buf.full and model.num_timesteps == N_STEPS * n_envs
        obs = buf.observations.reshape(N_STEPS, n_envs, 1, 128, 128)
        actions = buf.actions.reshape(N_STEPS, n_envs).astype(np.int64)
        starts = buf.episode_starts.reshape(N_STEPS, n_envs)
        rewards = buf.rewards.reshape(N_STEPS, n_envs)
        for i in range(n_envs):
            env = gym.make(ENV_ID, max_steps=MAX_STEPS)
            o, _ = env.reset(seed=model.seed + i)  # type: ignore[operator]
            assert starts[0, i] == 1.0
            for t in range(N_STEPS):
                # Another env's or another step's observation would differ (positions and noise).
                assert np.array_equal(obs[t, i], o), f"env {i} step {t}"
                o, r, term, trunc, _ = env.step(int(actions[t, i]))
                if not trunc:  # a time limit adds the bootstrapped value to the stored reward
                    assert rewards[t, i] == pytest.approx(float(r) * 0.01, rel=1e-5), f"env {i} step {t}"
                if term or trunc:
                    o, _ = env.reset()
                if t + 1 < N_STEPS:
                    assert starts[t + 1, i] == float(term or trunc)
            env.close()
        # Every stored log-probability and value is the policy's for that observation and action.
        flat = torch.as_tensor(buf.observations.reshape(-1, 1, 128, 128))
        with torch.no_grad():
            values, log_prob, _ = model.policy.evaluate_actions(
                model.policy.obs_to_tensor(flat.numpy())[0], torch.as_tensor(buf.actions.reshape(-1))
            )
        assert np.allclose(log_prob.numpy(), buf.log_probs.reshape(-1), atol=1e-5)
        assert np.allclose(values.numpy().reshape(-1), buf.values.reshape(-1), atol=1e-5)
    finally:
        monitor.close()


def test_an_early_stop_leaves_no_step_in_flight() -> None:
    model, monitor = _model(2, "pipelined")
    try:
        cb = StopAt(at=5)
        assert _collect(model, cb) is False and cb.seen == 5
        # A step left unread in a worker's pipe would be read here as the reset's answer.
        obs = monitor.reset()
        assert np.asarray(obs).shape == (2, 1, 128, 128)
    finally:
        monitor.close()


def test_close_with_half_the_envs_stepping_reads_only_their_replies() -> None:
    # SB3's close() waits for a reply from every env once any step is out: with one half in
    # flight it would wait for ever on the other half (an error mid-rollout ends in close()).
    venv = make_local_vec_env(ENV_ID, {"max_steps": MAX_STEPS}, 2)
    assert isinstance(venv, SplitSubprocVecEnv)
    venv.reset()
    venv.step_async_envs(np.array([0]), np.array([24]))
    closer = threading.Thread(target=venv.close, daemon=True)
    closer.start()
    closer.join(30.0)
    assert not closer.is_alive() and venv.closed
    assert not any(p.is_alive() for p in venv.processes)


def test_a_single_env_and_in_process_envs_collect_batched() -> None:
    venv = make_local_vec_env(ENV_ID, {"max_steps": MAX_STEPS}, 1)
    try:
        assert isinstance(venv, SplitSubprocVecEnv)
        assert _split_env(ScaledRewardMonitor(venv)) is None  # nothing to overlap
    finally:
        venv.close()
    dummy = make_local_vec_env(ENV_ID, {"max_steps": MAX_STEPS}, 2, in_process=True)
    assert _split_env(ScaledRewardMonitor(dummy)) is None
    dummy.close()


def test_collect_is_checked_and_both_modes_reproduce(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="collect must be"):
        TrainConfig(collect="overlapped").validate()  # type: ignore[arg-type]
    assert TrainConfig().collect == "batched"  # so that earlier runs reproduce
    cfg: dict[str, Any] = dict(
        env_id=ENV_ID, env_kwargs={"max_steps": 40}, workers=2, n_steps=32, batch_size=64,
        n_epochs=1, total_steps=128, checkpoint_every=10**6, target_kl=None,
    )  # fmt: skip
    for mode in ("batched", "pipelined"):
        a = train(TrainConfig(**{**cfg, "collect": mode}), tmp_path / f"{mode}-a", progress=False)
        b = train(TrainConfig(**{**cfg, "collect": mode}), tmp_path / f"{mode}-b", progress=False)
        assert (a.out / "episodes.csv").read_text() == (b.out / "episodes.csv").read_text(), mode
