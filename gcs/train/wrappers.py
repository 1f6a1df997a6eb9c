"""Reward scaling with raw rewards kept, and per-episode statistics, as one VecEnv wrapper.

PPO learns from ``reward * scale`` (the paper's rewards reach 100 per step: value targets that
large slow the critic down); what gets logged and reported is the raw reward. Episode records
carry the raw and scaled return, the length, the safe flight (the env's ``safe_flight_m`` at
the end, the per-episode MSF) and net progress (``progress.max_reach_m``, ``progress.area_m2``).
Done by the trainer, not the env, so local and remote workers give the same statistics.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn, VecEnvWrapper


@dataclass
class EpisodeRecord:
    """One finished episode. Distances in metres; ``step`` is the global env step at its end."""

    episode: int
    step: int
    env: int
    return_raw: float
    return_scaled: float
    length: int
    safe_flight_m: float
    #: Net progress: farthest horizontal distance from the start (m) and distinct area visited (m^2).
    progress_m: float
    area_m2: float
    collided: bool
    truncated: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _num(info: dict[str, Any], key: str, sub: str | None = None) -> float:
    v = info.get(key)
    if isinstance(v, dict):
        v = v.get(sub) if sub else None
    try:
        return float(v) if v is not None else float("nan")
    except (TypeError, ValueError):
        return float("nan")


class ScaledRewardMonitor(VecEnvWrapper):
    """Scales rewards for learning and records episodes with raw returns.

    ``info["episode"] = {"r": raw return, "l": length, "t": seconds}`` like SB3's VecMonitor,
    so SB3's own ``rollout/ep_rew_mean`` is raw too. Finished episodes queue in ``pending``
    for the logger to drain. Episodes cut short by a lost remote worker are not recorded.
    """

    def __init__(
        self, venv: VecEnv, scale: float = 1.0, step_offset: int = 0, episode_offset: int = 0
    ) -> None:
        super().__init__(venv)
        self.scale = float(scale)
        self.raw_returns = np.zeros(self.num_envs, dtype=np.float64)
        self.lengths = np.zeros(self.num_envs, dtype=np.int64)
        self.steps = int(step_offset)
        self.episodes = int(episode_offset)
        self.pending: list[EpisodeRecord] = []
        self.t0 = time.monotonic()

    def reset(self) -> VecEnvObs:
        self.raw_returns[:] = 0.0
        self.lengths[:] = 0
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        return self.account(*self.venv.step_wait())

    def account(
        self,
        obs: VecEnvObs,
        rewards: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]] | tuple[Any, ...],
    ) -> VecEnvStepReturn:
        """One step of every env, however it was collected: episode records, scaled rewards.

        ``step_wait`` calls it; a learner that steps the envs in parts (the pipelined
        collection) calls it once per step with the parts put back together.
        """
        raw = np.asarray(rewards, dtype=np.float64)
        self.raw_returns += raw
        self.lengths += 1
        self.steps += self.num_envs
        for i, done in enumerate(dones):
            if not done:
                continue
            info = infos[i]
            if not info.get("worker_lost"):
                self.episodes += 1
                ret = float(self.raw_returns[i])
                info["episode"] = {
                    "r": ret,
                    "l": int(self.lengths[i]),
                    "t": round(time.monotonic() - self.t0, 3),
                }
                self.pending.append(
                    EpisodeRecord(
                        episode=self.episodes,
                        step=self.steps,
                        env=i,
                        return_raw=ret,
                        return_scaled=ret * self.scale,
                        length=int(self.lengths[i]),
                        safe_flight_m=_num(
                            info, "safe_flight_m" if "safe_flight_m" in info else "distance_m"
                        ),
                        progress_m=_num(info, "progress", "max_reach_m"),
                        area_m2=_num(info, "progress", "area_m2"),
                        collided=bool(info.get("collided", False)),
                        truncated=bool(info.get("TimeLimit.truncated", False)),
                    )
                )
            self.raw_returns[i] = 0.0
            self.lengths[i] = 0
        return obs, (raw * self.scale).astype(np.float32), dones, list(infos)

    def drain(self) -> list[EpisodeRecord]:
        out, self.pending = self.pending, []
        return out
