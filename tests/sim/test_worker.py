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

from gcs.train.remote import WorkerError, WorkerLostError, ZenohVecEnv, wait_for_workers
from shared import trainproto as tp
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
        # What the remote envs cannot serve is an error, never a silent None.
        assert remote.get_attr("render_mode") == [None]
        with pytest.raises(AttributeError, match="arena_map"):
            remote.get_attr("arena_map")
        with pytest.raises(AttributeError):
            remote.env_method("render_rgbd")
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
    assert Procs.wait_exit(p, 15) == 0, Procs.output(p)

    def gone() -> bool:
        return not list(hub.liveliness().get(keys.alive_any(), timeout=0.5))

    assert wait_until(gone, 10.0)


def test_sigterm_while_the_env_is_built_exits_cleanly(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    # The handlers go in before the env is built and before the liveliness token: a SIGTERM
    # that early (compose stopping a replica it just started) is a clean exit, not -15.
    pool = _pool()
    p = start_worker(procs, zenoh_endpoint, pool, 0, "--arena", "meta")
    assert wait_until(lambda: "building env" in Procs.output(p) or p.poll() is not None, 60.0)
    p.terminate()
    assert Procs.wait_exit(p, 30) == 0, Procs.output(p)
    assert "stopping" in Procs.output(p)
    assert not list(hub.liveliness().get(TrainKeys(pool).alive_any(), timeout=0.5))


def test_malformed_replies_are_a_clear_error_not_a_hang(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    # A stand-in worker on a real session that answers info and reset properly and step with
    # garbage (say, a worker of another build): the trainer fails at once with what was wrong.
    fake, trainer = zenoh_pair
    pool = _pool()
    keys = TrainKeys(pool)
    codec = tp.ObsCodec((1, 128, 128), np.uint8)
    space = tp.SpaceDesc.of((1, 128, 128), np.uint8, 0, 255)
    obs = np.zeros((1, 128, 128), np.uint8)
    info_body = tp.encode_info_reply({"env_id": "fake", "env_kwargs": {}}, space, 49)

    def reply(q: zenoh.Query, payload: bytes, att: bytes | None = None) -> None:
        q.reply(q.key_expr, payload, attachment=att)

    def on_reset(q: zenoh.Query) -> None:
        reply(q, *tp.encode_reset_reply(codec, obs, {}))

    qs = [
        fake.declare_queryable(keys.info(0), lambda q: reply(q, info_body)),
        fake.declare_queryable(keys.reset(0), on_reset),
        fake.declare_queryable(keys.step(0), lambda q: reply(q, b"\0" * 10, b'{"v": 1, "reward": "x"}')),
    ]
    token = fake.liveliness().declare_token(keys.alive(0))
    venv = ZenohVecEnv(trainer, pool, 1, timeout_s=20.0, discover_timeout_s=20.0)
    try:
        assert np.asarray(venv.reset()).shape == (1, 1, 128, 128)
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match=r"malformed reply.*'reward' must be a number"):
            venv.step(np.array([24]))
        assert time.monotonic() - t0 < 5.0  # far inside the 20 s query timeout
    finally:
        venv.close()
        token.undeclare()
        for q in qs:
            q.undeclare()
