"""Remote workers ship camera frames; the trainer side estimates depth and makes the pilot's view."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import zenoh

from gcs.depth import make_backend
from gcs.policy.files import load_policy, make_contract
from gcs.train.config import TrainConfig
from gcs.train.estimated import EstimatorFailedError, FrameToView, PilotView, remote_estimator
from gcs.train.remote import WorkerError, ZenohVecEnv, wait_for_workers
from gcs.train.trainer import train
from shared import trainproto as tp
from shared.transport import ZenohOptions
from tests.conftest import Procs, zenoh_flags

SIM = "sim:MavNav-v0"
KWARGS: dict[str, Any] = {"arena": "hallway", "max_steps": 30}


def _workers(procs: Procs, endpoint: str, pool: str, n: int, *extra: str) -> None:
    for i in range(n):
        procs.start(
            "-m", "sim", "worker", "--pool", pool, "--index", str(i), "--arena", "hallway",
            "--max-steps", "30", *extra, *zenoh_flags(endpoint, False), name=f"{pool}{i}",
        )  # fmt: skip


def test_frame_codec_round_trips_and_refuses_what_does_not_fit() -> None:
    c = tp.FrameCodec()
    a, b = b"\xff\xd8first", b"\xff\xd8second frame"
    assert c.decode(c.encode(a) + c.encode(b), 2) == [a, b]
    with pytest.raises(tp.ProtocolError, match="after its 1 frame"):
        c.decode(c.encode(a) + c.encode(b), 1)
    with pytest.raises(tp.ProtocolError, match="does not fit"):
        c.decode(c.encode(a)[:-1], 1)
    with pytest.raises(tp.ProtocolError, match="ends before frame 2"):
        c.decode(c.encode(a), 2)
    with pytest.raises(tp.ProtocolError, match="jpeg_quality 0"):
        tp.FrameRequest(320, 240, 0)
    req = tp.decode_reset_request(tp.encode_reset_request(3, None, "me", tp.FrameRequest(320, 240, 85)))
    assert req.frames == tp.FrameRequest(320, 240, 85) and req.seed == 3
    assert tp.decode_reset_request(tp.encode_reset_request(3, None, "me")).frames is None
    # A reply of observations where frames were asked for (an older worker) is refused by name.
    obs = tp.ObsCodec((1, 2), "uint8")
    payload, att = tp.encode_reset_reply(obs, np.zeros((1, 2), np.uint8), {})
    with pytest.raises(tp.ProtocolError, match="shipped observations, this side expects frames"):
        tp.decode_reset_reply(c, payload, att)


def test_shipped_frames_give_the_pilots_view_of_the_same_frame(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    pool = "framespool"
    _workers(procs, zenoh_endpoint, pool, 1)
    wait_for_workers(hub, pool, 1, timeout_s=60.0)
    frames, to_view = remote_estimator({"depth": "student"})
    venv = ZenohVecEnv(hub, pool, 1, timeout_s=20.0, frames=frames, to_view=to_view)
    # The same env here, seeded alike: its rendered frame through the local pilot path.
    env = gym.make(SIM, **KWARGS)
    local = PilotView(make_backend("student", engine="onnxruntime", threads=1))  # the estimator's engine
    try:
        assert venv.remote_info["ships_frames"] is True
        venv.seed(7)
        remote = np.asarray(venv.reset())
        env.reset(seed=7)
        assert remote.shape == (1, 1, 128, 128) and remote.dtype == np.uint8
        np.testing.assert_array_equal(remote[0, 0], local.render(env))
        for action in (24, 3, 45, 24):
            venv.step_async(np.array([action]))
            obs, _, done, _ = venv.step_wait()
            assert isinstance(obs, np.ndarray)
            env.step(action)
            if done[0]:
                break
            np.testing.assert_array_equal(obs[0, 0], local.render(env))
        # Back to plain observations: a frame-less venv on the same worker gets the env's view.
        plain = ZenohVecEnv(hub, pool, 1, timeout_s=20.0)
        try:
            plain.seed(7)
            truth = np.asarray(plain.reset())
        finally:
            plain.close()
        own, _ = env.reset(seed=7)
        np.testing.assert_array_equal(truth[0], own)
        assert not np.array_equal(truth[0, 0], remote[0, 0])  # the student's view is not the simulator's
    finally:
        venv.close()
        env.close()


def test_ppo_trains_on_remote_workers_frames_with_the_trainers_estimator(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path
) -> None:
    pool = "framestrain"
    _workers(procs, zenoh_endpoint, pool, 2)
    wait_for_workers(hub, pool, 2, timeout_s=60.0)
    cfg = TrainConfig(
        env_id=SIM,
        env_kwargs=dict(KWARGS),
        workers=0,
        remote_workers=2,
        pool=pool,
        estimator={"depth": "student"},
        n_steps=32,
        batch_size=64,
        n_epochs=1,
        total_steps=64,
        checkpoint_every=64,
        target_kl=None,
        worker_timeout_s=20.0,
        discover_timeout_s=60.0,
    )
    res = train(
        cfg, tmp_path, progress=False, zenoh_opts=ZenohOptions(connect=[zenoh_endpoint], multicast=False)
    )
    assert res.steps == 64 and res.policy is not None
    assert load_policy(res.policy, make_contract()).view.version == 1


def test_frame_to_view_refuses_a_view_its_depth_cannot_make() -> None:
    from shared.view import FAR_REF_CONTRACT, ViewContractError

    fv = FrameToView(make_backend("student", threads=1))
    with pytest.raises(ViewContractError, match="needs metric depth"):
        fv.use_view(FAR_REF_CONTRACT)
    with pytest.raises(EstimatorFailedError, match="gave no view of a worker's frame"):
        fv(b"not a jpeg")


def test_an_estimator_needs_workers_whose_env_observes_the_depth_view(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    pool = "framesrgb"
    _workers(procs, zenoh_endpoint, pool, 1, "--obs", "rgb")
    wait_for_workers(hub, pool, 1, timeout_s=60.0)
    frames, to_view = remote_estimator({"depth": "student"})
    with pytest.raises(WorkerError, match=r"observes \(3, 128, 128\) uint8, not the \(1, 128, 128\)"):
        ZenohVecEnv(hub, pool, 1, timeout_s=20.0, frames=frames, to_view=to_view)
