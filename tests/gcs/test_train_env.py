"""A small registered Gymnasium env with the simulator env's contract, for trainer tests.

Registered as ``tests.gcs.test_train_env:ToyNav-v0`` so spawned workers and ``python -m sim
worker --env-id`` reach it through the Gymnasium registry exactly like ``sim:MavNav-v0``: a
fake registered like the real one (uint8 (1,128,128) view, Discrete(49), the info keys the
trainer logs, terminated on collision, truncated on the step limit). A point flies in a square
room; the view darkens with distance to the wall ahead. The contract tests run here too.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from shared.grid import ActionGrid
from shared.policy_settings import PolicySettings

ENV_ID = "tests.gcs.test_train_env:ToyNav-v0"


class ToyNav(gym.Env[np.ndarray, np.int64]):
    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium's class attribute

    def __init__(
        self,
        arena: str = "toy",
        density: str | None = None,
        obs: str = "depth",
        mode: str = "step",
        max_steps: int = 60,
        cap_m: float | None = None,
        size_m: float = 8.0,
        seed: int | None = None,
        step_m: float = 0.4,
    ) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (1, 128, 128), np.uint8)
        self.action_space = gym.spaces.Discrete(49)
        self.grid = ActionGrid(step_m=step_m)
        self.obs_kind = obs
        self.mode = mode
        self.max_steps = max_steps
        self.cap_m = cap_m
        self.size_m = size_m
        self.arena = arena
        self._ramp = np.linspace(0.0, 1.0, 128, dtype=np.float32)[None, :, None]
        self.pos = np.zeros(2)
        self.yaw = 0.0
        self.t = 0
        self.distance_m = 0.0
        self.start = np.zeros(2)

    def _ahead_m(self) -> float:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ts = []
        for p, d in ((self.pos[0], c), (self.pos[1], s)):
            if d > 1e-9:
                ts.append((self.size_m - p) / d)
            elif d < -1e-9:
                ts.append(-p / d)
        return float(min(ts)) if ts else 1e3

    def _obs(self) -> np.ndarray:
        near = 1.0 / max(self._ahead_m(), 0.2)
        noise = self.np_random.integers(0, 8, size=(1, 128, 128), dtype=np.uint8)
        img = np.clip(255.0 * near * (0.5 + self._ramp), 0, 247).astype(np.uint8)
        return img + noise

    def _info(self, collided: bool = False) -> dict[str, Any]:
        return {
            "distance_m": self.distance_m,
            "safe_flight_m": self.distance_m,
            "progress": {"max_reach_m": float(np.linalg.norm(self.pos - self.start)), "area_m2": 1.0},
            "pose": [float(self.pos[0]), float(self.pos[1]), 1.0, math.degrees(self.yaw)],
            "collided": collided,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options and "start_index" in options:
            r = np.random.default_rng(int(options["start_index"]))
            self.pos = r.uniform(1.0, self.size_m - 1.0, 2)
            self.yaw = float(r.uniform(-math.pi, math.pi))
        else:
            self.pos = self.np_random.uniform(1.0, self.size_m - 1.0, 2)
            self.yaw = float(self.np_random.uniform(-math.pi, math.pi))
        self.start = self.pos.copy()
        self.t = 0
        self.distance_m = 0.0
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        m = self.grid.decode(int(action))
        self.yaw += math.radians(m.yaw_deg)
        step = self.grid.step_m
        self.pos = self.pos + step * np.array([math.cos(self.yaw), math.sin(self.yaw)])
        self.t += 1
        collided = bool(np.any(self.pos < 0) or np.any(self.pos > self.size_m))
        if collided:
            reward = -10.0
        else:
            self.distance_m += step
            reward = 100.0 / max(20.0 / max(self._ahead_m(), 0.1), 1.0)
        capped = self.cap_m is not None and self.distance_m >= self.cap_m
        truncated = (self.t >= self.max_steps or capped) and not collided
        return self._obs(), float(reward), collided, truncated, self._info(collided)

    def policy_settings(self) -> PolicySettings:
        return PolicySettings(obs="depth" if self.obs_kind == "depth" else "rgb", grid=self.grid)

    def arena_map(self) -> dict[str, Any]:
        occ = np.zeros((80, 80), dtype=bool)
        occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
        return {"occupancy": occ, "extent": (0.0, self.size_m, 0.0, self.size_m), "cell_m": 0.1}


if "ToyNav-v0" not in gym.registry:
    gym.register("ToyNav-v0", entry_point="tests.gcs.test_train_env:ToyNav")


def test_toy_env_meets_the_env_contract() -> None:
    env = ToyNav()
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.uint8 and obs.shape == (1, 128, 128)
    assert {"distance_m", "progress", "pose", "collided"} <= set(info)
    env.reset(seed=3, options={"start_index": 2})
    first = env.pos.copy()
    env.reset(seed=9, options={"start_index": 2})
    assert np.array_equal(env.pos, first)  # fixed start poses do not depend on the seed
