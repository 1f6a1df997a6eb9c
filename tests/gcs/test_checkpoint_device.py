"""Checkpoints and policy files load on any device: saved as CPU tensors, read with an explicit map location.

No GPU here, so a GPU-written file is made the way torch writes one: while the fixture
``gpu_tagged_saves`` is active, ``torch.save`` records every storage's location as ``cuda:0``
(a serialisation tagger registered ahead of torch's own). Such a file fails to load on this
machine without ``map_location``, exactly like one from a GPU run (checked first, so the fixture
is known to be faithful); the project's loaders must still read it. What is not tested here: a
file from a real GPU (none has been made yet; commit one as a fixture when a GPU is at hand).
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.serialization as ts
from stable_baselines3.common.vec_env import DummyVecEnv

from gcs.policy.files import load_policy, make_contract, save_policy
from gcs.policy.net import DPPONet, obs_space
from gcs.train.checkpoint import save_checkpoint
from gcs.train.config import TrainConfig
from gcs.train.trainer import LearnerPPO, build_model, load_checkpoint, to_cpu

pytestmark = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")


def _cuda_tag(storage: Any) -> str | None:
    return "cuda:0" if storage.device.type == "cpu" else None


def _no_deserialize(storage: Any, location: str) -> None:
    return None  # never claims a storage: torch's own deserialisers decide


@pytest.fixture
def gpu_tagged_saves() -> Iterator[None]:
    # torch.serialization has no public way to remove a tagger: the registry list is edited back.
    ts.register_package(0, _cuda_tag, _no_deserialize)
    try:
        yield
    finally:
        ts._package_registry[:] = [e for e in ts._package_registry if e[1] is not _cuda_tag]


def _needs_a_gpu_without_map_location(data: bytes) -> None:
    with pytest.raises(RuntimeError, match="CUDA device"):
        torch.load(io.BytesIO(data), weights_only=True)


class _DepthEnv(gym.Env[np.ndarray, np.int64]):
    observation_space = obs_space()
    action_space = gym.spaces.Discrete(49)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


VIEW = np.random.default_rng(0).integers(0, 256, (128, 128), dtype=np.uint8)


def test_a_gpu_written_policy_file_flies_on_the_cpu(gpu_tagged_saves: None, tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = DPPONet().eval()
    path = save_policy(tmp_path / "gpu.pt", net, make_contract())
    ts._package_registry[:] = [e for e in ts._package_registry if e[1] is not _cuda_tag]
    _needs_a_gpu_without_map_location(path.read_bytes())
    pol = load_policy(path, make_contract(), device="cpu")
    assert pol.device == torch.device("cpu")
    with torch.inference_mode():
        want = torch.softmax(net(torch.from_numpy(VIEW))[0][0], -1).numpy()
    np.testing.assert_allclose(pol.probs(VIEW), want, rtol=1e-5, atol=1e-7)


def test_a_gpu_written_training_checkpoint_resumes_and_flies_on_the_cpu(
    gpu_tagged_saves: None, tmp_path: Path
) -> None:
    venv = DummyVecEnv([_DepthEnv])
    cfg = TrainConfig(n_steps=16, batch_size=16, n_epochs=1, workers=1)
    model = build_model(cfg, venv, device="cpu")
    assert isinstance(model, LearnerPPO)
    model.learn(16)  # Adam has moments to save
    contract = make_contract()
    ckpt = save_checkpoint(model, tmp_path, contract, {"summary": {}})
    ts._package_registry[:] = [e for e in ts._package_registry if e[1] is not _cuda_tag]
    with zipfile.ZipFile(ckpt) as zf:
        _needs_a_gpu_without_map_location(zf.read("policy.pth"))
        _needs_a_gpu_without_map_location(zf.read("policy.optimizer.pth"))
    # Resume as the trainer does, on this machine's device.
    resumed = load_checkpoint(ckpt, venv, "cpu")
    assert resumed.device == torch.device("cpu") and resumed.num_timesteps == model.num_timesteps
    for k, v in model.policy.state_dict().items():
        assert torch.equal(resumed.policy.state_dict()[k], v), k
    state = resumed.policy.optimizer.state_dict()["state"]
    assert state and all(s["exp_avg"].device.type == "cpu" for s in state.values())
    resumed.learn(16, reset_num_timesteps=False)  # and it trains on
    # Fly it: the stamped zip is a policy for gcs fly / gcs eval.
    pol = load_policy(ckpt, contract, device="cpu")
    action, probs = pol.act(VIEW)
    assert 0 <= action < 49 and abs(float(probs.sum()) - 1.0) < 1e-5
    venv.close()


def test_learner_checkpoints_are_written_as_cpu_tensors() -> None:
    """What LearnerPPO saves: every tensor detached and on the CPU (on this machine the mapping
    is all that can be checked: the tensors start on the CPU)."""
    w = torch.ones(3, requires_grad=True) * 2
    nested = {"state": {0: {"step": torch.tensor(3.0), "exp_avg": w}}, "param_groups": [{"lr": 3e-4}]}
    out = to_cpu(nested)
    t = out["state"][0]["exp_avg"]
    assert t.device.type == "cpu" and not t.requires_grad and torch.equal(t, w.detach())
    assert out["param_groups"] == [{"lr": 3e-4}]
    model = build_model(TrainConfig(n_steps=16, batch_size=16, workers=1), DummyVecEnv([_DepthEnv]))
    params = model.get_parameters()
    assert set(params) == {"policy", "policy.optimizer"}
    tensors = [v for v in params["policy"].values() if isinstance(v, torch.Tensor)]
    assert tensors and all(v.device.type == "cpu" and not v.requires_grad for v in tensors)
