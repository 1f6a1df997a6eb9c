"""``python -m sim worker``: the remote training env over real Zenoh, against a local env.

Real processes, real Zenoh sessions on loopback (scouting off, explicit endpoints), the real
simulator env for the rollout comparison and the registered toy env where only the protocol
matters. Every wait is a condition polled against a deadline.
"""

from __future__ import annotations

import signal
import subprocess
import time
import uuid
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import zenoh
from stable_baselines3.common.vec_env import DummyVecEnv

from gcs.train.remote import WorkerLostError, ZenohVecEnv, wait_for_workers
from shared.keys import TrainKeys
from shared.transport import wait_until
from tests.conftest import Procs, zenoh_flags
from tests.gcs.test_train_env import ENV_ID as TOY_ID


def _pool() -> str:
    return f"t{uuid.uuid4().hex[:8]}"


def start_worker(procs: Procs, endpoint: str, pool: str, index: int, *extra: str) -> subprocess.Popen[bytes]:
    return procs.start(
        "-m", "sim", "worker", "--pool", pool, "--index", str(index), *extra, *zenoh_flags(endpoint, False),
        name=f"worker{index}",
    )  # fmt: skip


def test_remote_rollout_equals_local(hub: zenoh.Session, zenoh_endpoint: str, procs: Procs) -> None:
    pool = _pool()
    kw: dict[str, Any] = {"arena": "hallway", "max_steps": 25, "obs": "depth"}
    start_worker(procs, zenoh_endpoint, pool, 0, "--arena", "hallway", "--max-steps", "25", "--obs", "depth")
    remote = ZenohVecEnv(hub, pool, 1, timeout_s=20.0, discover_timeout_s=60.0)
    local = DummyVecEnv([lambda: gym.make("sim:MavNav-v0", **kw)])
    try:
        assert remote.observation_space == local.observation_space
        assert remote.remote_info["env_kwargs"] == kw
        remote.seed(7)
        local.seed(7)
        assert np.array_equal(np.asarray(remote.reset()), np.asarray(local.reset()))
        rng = np.random.default_rng(0)
        ends = 0
        for _ in range(60):
            a = rng.integers(0, 49, size=1)
            ro_, rr, rd, ri = remote.step(a)
            lo_, lr, ld, li = local.step(a)
            ro, lo = np.asarray(ro_), np.asarray(lo_)
            assert np.array_equal(ro, lo)
            assert ro.dtype == np.uint8
            assert np.array_equal(rr, lr) and np.array_equal(rd, ld)
            assert ri[0]["safe_flight_m"] == li[0]["safe_flight_m"]
            if rd[0]:
                ends += 1
                assert np.array_equal(ri[0]["terminal_observation"], li[0]["terminal_observation"])
                assert ri[0]["TimeLimit.truncated"] == li[0]["TimeLimit.truncated"]
        assert ends >= 2  # the comparison crossed auto-resets
    finally:
        remote.close()
        local.close()


def test_lost_worker_is_replaced_then_a_clear_error(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    pool = _pool()
    ps = {i: start_worker(procs, zenoh_endpoint, pool, i, "--env-id", TOY_ID) for i in range(3)}
    wait_for_workers(hub, pool, 3, timeout_s=60.0)
    venv = ZenohVecEnv(hub, pool, 2, timeout_s=1.5, discover_timeout_s=10.0)
    try:
        first, second = venv.workers
        (spare,) = {0, 1, 2} - {first, second}
        venv.seed(0)
        venv.reset()
        for _ in range(5):
            venv.step(np.array([24, 24]))
        # kill -9 mid-rollout: the next step notices, swaps in the spare and ends that episode.
        ps[first].kill()
        ps[first].wait(10)
        t0 = time.monotonic()
        obs_, _, dones, infos = venv.step(np.array([24, 24]))
        obs = np.asarray(obs_)
        assert time.monotonic() - t0 < 3.0
        assert dones[0] and infos[0]["worker_lost"] and infos[0]["TimeLimit.truncated"]
        assert infos[0]["terminal_observation"].shape == (1, 128, 128)
        assert venv.workers == [spare, second]
        assert obs.shape == (2, 1, 128, 128)
        for _ in range(3):
            venv.step(np.array([10, 30]))
        # A hung worker (SIGSTOP) and no spare left: a clear error within the query timeout, no hang.
        ps[second].send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(WorkerLostError, match="no spare worker"):
            for _ in range(5):
                venv.step(np.array([24, 24]))
        assert time.monotonic() - t0 < 5.0
    finally:
        ps[second].send_signal(signal.SIGCONT)
        venv.close()


def test_worker_picks_its_own_number_and_stops_on_sigterm(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    pool = _pool()
    # No --index: a random number, so replicas started together (compose) never share one.
    p = procs.start(
        "-m", "sim", "worker", "--pool", pool, "--env-id", TOY_ID,
        *zenoh_flags(zenoh_endpoint, False), name="w",
    )  # fmt: skip
    (index,) = wait_for_workers(hub, pool, 1, timeout_s=60.0)
    assert index >= 1000
    keys = TrainKeys(pool)
    p.terminate()
    assert p.wait(15) == 0, Procs.output(p)

    def gone() -> bool:
        return not list(hub.liveliness().get(keys.alive_any(), timeout=0.5))

    assert wait_until(gone, 10.0)
