"""Local simulator workers: one spawned process per env, envs made through the Gymnasium registry."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import SubprocVecEnv

from shared.policy_settings import PolicySettings

log = logging.getLogger(__name__)


class EnvFactory:
    """A picklable env constructor for spawned workers (a lambda would not survive ``spawn``)."""

    def __init__(self, env_id: str, kwargs: dict[str, Any], estimator: dict[str, Any] | None = None) -> None:
        self.env_id = env_id
        self.kwargs = dict(kwargs)
        #: When set, the env observes the pilot's view of its render (``gcs.train.estimated``).
        self.estimator = dict(estimator) if estimator is not None else None

    def __call__(self) -> gym.Env[Any, Any]:
        # One thread per worker: the box has 2 cores and the trainer needs one of them.
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover - torch is a dependency
            pass
        env = gym.make(self.env_id, **self.kwargs)
        if self.estimator is None:
            return env
        from gcs.train.estimated import make_estimated_env

        return make_estimated_env(env, self.estimator)


class SplitSubprocVecEnv(SubprocVecEnv):
    """SB3's SubprocVecEnv that can also step a subset of its envs, so a learner can pipeline.

    ``step_async_envs(idx, actions)`` sends one step to the envs ``idx`` only and
    ``step_wait_envs(idx)`` collects their results; while those envs step, the learner computes
    the next actions of the others (``gcs.train.trainer.LearnerPPO``, ``collect="pipelined"``).
    The workers and their messages are SB3's own: a worker still resets itself when its episode
    ends and puts the last observation in ``info["terminal_observation"]``.

    The env keeps which envs have a step in flight: ``reset`` and ``close`` first read their
    replies (:meth:`drain`), where SB3's ``close`` would wait for a reply from every env and
    ``reset`` would read a step's reply as its own.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._in_flight: set[int] = set()

    def step_async_envs(self, idx: np.ndarray, actions: np.ndarray) -> None:
        for i, action in zip(idx, actions, strict=True):
            self.remotes[int(i)].send(("step", action))
            self._in_flight.add(int(i))
        self.waiting = True

    def step_wait_envs(
        self, idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """(observations, rewards, dones, infos) of the envs ``idx``, stacked in that order."""
        results = []
        for i in idx:
            results.append(self.remotes[int(i)].recv())
            self._in_flight.discard(int(i))
        self.waiting = bool(self._in_flight)
        obs, rews, dones, infos, reset_infos = zip(*results, strict=True)
        # SB3's own step_wait and reset leave a tuple here.
        kept = list(self.reset_infos)
        for i, r in zip(idx, reset_infos, strict=True):
            kept[int(i)] = r
        self.reset_infos = kept
        return np.stack(obs), np.stack(rews), np.stack(dones), list(infos)

    def drain(self) -> None:
        """Read and drop the replies of the steps still in flight (a rollout stopped early)."""
        for i in sorted(self._in_flight):
            self.remotes[i].recv()
        self._in_flight.clear()
        self.waiting = False

    def reset(self) -> Any:
        self.drain()
        return super().reset()

    def close(self) -> None:
        if not self.closed:
            self.drain()
        super().close()


@contextmanager
def _single_thread_children() -> Iterator[None]:
    """Spawned children read OMP/MKL thread counts from the environment at start."""
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
    old = {n: os.environ.get(n) for n in names}
    try:
        for n in names:
            os.environ[n] = "1"
        yield
    finally:
        for n, v in old.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


def make_local_vec_env(
    env_id: str,
    kwargs: dict[str, Any],
    n: int,
    in_process: bool = False,
    estimator: dict[str, Any] | None = None,
) -> Any:
    """``n`` local envs as an SB3 VecEnv: SplitSubprocVecEnv (spawn) or, with ``in_process``, DummyVecEnv."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    fns: list[Callable[[], gym.Env[Any, Any]]] = [EnvFactory(env_id, kwargs, estimator) for _ in range(n)]
    if in_process:
        return DummyVecEnv(fns)
    with _single_thread_children():
        # spawn, never fork: each worker opens its own resources (pybullet, Zenoh) from scratch.
        return SplitSubprocVecEnv(fns, start_method="spawn")


def probe_env(env_id: str, kwargs: dict[str, Any]) -> PolicySettings:
    """Make one env here with the run's kwargs, read its policy settings, close it.

    Before any worker is spawned: a bad setting (an unknown arena, a misspelt kwarg, a bad value)
    is one ValueError here instead of a traceback from every worker, and the contract comes from
    what an env instance really uses. Cheap (well under a second for the simulator).
    """
    from gcs.policy.files import env_policy_settings

    try:
        env = gym.make(env_id, **kwargs)
    except (ValueError, TypeError, KeyError, ImportError, gym.error.Error) as e:
        # gymnasium appends the kwargs to a TypeError's message: the part before says it all.
        why = str(e).splitlines()[0].split(" was raised from the environment creator")[0]
        raise ValueError(f"env {env_id} refused its settings {kwargs}: {why}") from None
    try:
        return env_policy_settings(env)
    finally:
        env.close()
