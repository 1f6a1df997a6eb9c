"""The simulator's env provides what ``shared.sim_env`` declares the GCS relies on."""

from __future__ import annotations

import typing

import gymnasium as gym
import numpy as np
import pytest

from shared.policy_settings import PolicySettings
from shared.sim_env import ENV_ID, MavNavExtras, StepInfo, extras, pose_xy


def test_the_declared_env_has_the_extras_and_the_info_keys() -> None:
    env = gym.make(ENV_ID, arena="hallway", seed=0, obs="depth", max_steps=5)
    try:
        inner = extras(env)
        assert isinstance(inner, MavNavExtras) and isinstance(inner.policy_settings(), PolicySettings)
        _, info = env.reset(seed=0, options={"start_index": 0})
        _, _, _, _, info = env.step(env.action_space.sample())
        declared = set(typing.get_type_hints(StepInfo)) - {"truth_obs"}  # truth_obs: a wrapper's
        assert declared <= set(info), declared - set(info)
        assert len(info["pose"]) == 4 and pose_xy(info) == (float(info["pose"][0]), float(info["pose"][1]))
        progress = typing.get_type_hints(StepInfo)["progress"]
        assert set(info["progress"]) == set(typing.get_type_hints(progress))
        rgb, depth = inner.render_rgbd(64, 48)
        assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
        assert depth.shape == (48, 64) and depth.dtype == np.float32
        p = inner.start_pose(0)
        assert all(isinstance(getattr(p, a), float) for a in ("x", "y", "z", "yaw_deg"))
        assert inner.arena_map() is not None
    finally:
        env.close()


def test_an_env_without_the_extras_is_named() -> None:
    named = "lacks policy_settings, render_rgbd, start_pose, arena_map, turn, depth_m"
    with pytest.raises(TypeError, match=named):
        extras(object())
