"""The D-PPO network, policy files and their contract, SB3 export, and the heuristic baseline."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from gcs.pilot.heuristic import HeuristicPolicy
from gcs.policy.files import (
    CONTRACT_MEMBER,
    ContractMismatchError,
    PolicyFileError,
    contract_diff,
    export_sb3,
    load_policy,
    make_contract,
    save_policy,
    stamp_sb3_zip,
)
from gcs.policy.net import DPPOExtractor, DPPONet, DPPOTrunk, obs_space, param_count, sb3_policy_kwargs
from shared.grid import ActionGrid
from shared.view import ViewContract

# conv 1->96 7x7, 96->64 5x5, 2x 64->64 3x3; dense 576->1024->256->128; heads 49 + 1.
EXPECTED_TRUNK = (
    (96 * 1 * 49 + 96)
    + (64 * 96 * 25 + 64)
    + 2 * (64 * 64 * 9 + 64)
    + (576 * 1024 + 1024)
    + (1024 * 256 + 256)
    + (256 * 128 + 128)
)
EXPECTED_NET = EXPECTED_TRUNK + (128 * 49 + 49) + (128 + 1)


class _DepthEnv(gym.Env[np.ndarray, np.int64]):
    observation_space = obs_space()
    action_space = gym.spaces.Discrete(49)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.observation_space.sample(), 1.0, False, False, {}


def _ppo(**policy_kwargs: Any) -> Any:
    from stable_baselines3 import PPO

    from gcs.train.tblog import quiet_logger

    kw = {**sb3_policy_kwargs(), **policy_kwargs}
    model = PPO(
        "CnnPolicy",
        _DepthEnv(),
        policy_kwargs=kw,
        n_steps=16,
        batch_size=16,
        n_epochs=1,
        device="cpu",
        seed=0,
    )
    model.set_logger(quiet_logger())
    return model


def test_shapes_and_parameter_count() -> None:
    net = DPPONet()
    assert net.trunk.n_flatten == 64 * 3 * 3
    assert param_count(net.trunk) == EXPECTED_TRUNK
    assert param_count(net) == EXPECTED_NET
    x = torch.randint(0, 256, (3, 1, 128, 128), dtype=torch.uint8)
    logits, value = net(x)
    assert logits.shape == (3, 49) and value.shape == (3,)
    assert logits.dtype == torch.float32
    # Intermediate shapes as stated in the docstring.
    shapes = []
    h = x.float()
    for layer in net.trunk.cnn:
        h = layer(h)
        shapes.append(tuple(h.shape[1:]))
    assert shapes[0] == (96, 31, 31) and shapes[2] == (96, 15, 15)
    assert shapes[5] == (64, 7, 7) and shapes[10] == (64, 3, 3)
    # (H, W) and (B, H, W) inputs too.
    assert net(x[0, 0])[0].shape == (1, 49)
    assert net(x[:, 0])[0].shape == (3, 49)


def test_input_is_scaled_inside() -> None:
    trunk = DPPOTrunk()
    x = torch.randint(0, 256, (2, 1, 128, 128), dtype=torch.uint8)
    assert torch.allclose(trunk(x), trunk(x.float()))


def test_bf16_and_channels_last_keep_fp32_logits() -> None:
    torch.manual_seed(0)
    net = DPPONet().eval()
    x = torch.randint(0, 256, (4, 1, 128, 128), dtype=torch.uint8)
    with torch.no_grad():
        ref, _ = net(x)
        net.set_channels_last(True)
        cl, _ = net(x)
        net.bf16 = True
        bf, _ = net(x)
        lp = net.log_probs(x)
    assert torch.allclose(ref, cl, atol=1e-5)
    assert bf.dtype == torch.float32 and lp.dtype == torch.float32
    assert torch.allclose(torch.softmax(ref, -1), torch.softmax(bf, -1), atol=2e-2)


def test_extractor_is_the_trunk_in_sb3_and_exports_exactly(tmp_path: Path) -> None:
    model = _ppo()
    assert isinstance(model.policy.features_extractor, DPPOExtractor)
    assert model.policy.features_extractor.features_dim == 128
    assert model.policy.action_net.in_features == 128
    assert param_count(model.policy.features_extractor) == EXPECTED_TRUNK
    model.learn(16)  # a tiny update so the weights are not the init
    contract = make_contract()
    out = export_sb3(model, tmp_path / "p.pt", contract, meta={"steps": 16})
    pol = load_policy(out, contract)
    obs = np.random.default_rng(1).integers(0, 256, (2, 1, 128, 128), dtype=np.uint8)
    with torch.no_grad():
        t, _ = model.policy.obs_to_tensor(obs)
        sb3_logits = model.policy.get_distribution(t).distribution.logits
        sb3_value = model.policy.predict_values(t)[:, 0]
        logits, value = pol.net(torch.from_numpy(obs))
    assert torch.allclose(torch.log_softmax(logits, -1), sb3_logits, atol=1e-5)
    assert torch.allclose(value, sb3_value, atol=1e-5)
    assert pol.meta["steps"] == 16
    a, p = pol.act(obs[0, 0])
    assert 0 <= a < 49 and p.shape == (49,) and abs(float(p.sum()) - 1) < 1e-5


def test_sb3_zip_loads_with_its_stamped_contract(tmp_path: Path) -> None:
    model = _ppo()
    z = tmp_path / "ckpt.zip"
    model.save(z)
    contract = make_contract()
    with pytest.raises(PolicyFileError, match="no contract"):
        load_policy(z, contract)
    stamp_sb3_zip(z, contract, meta={"run": "a"})
    stamp_sb3_zip(z, contract, meta={"run": "b"})  # restamping replaces, never duplicates
    with zipfile.ZipFile(z) as zf:
        assert zf.namelist().count(CONTRACT_MEMBER) == 1
    pol = load_policy(z, contract)
    assert pol.meta["run"] == "b"
    from stable_baselines3 import PPO

    PPO.load(z, device="cpu")  # SB3 itself still loads the stamped zip
    obs = np.zeros((1, 1, 128, 128), dtype=np.uint8)
    with torch.no_grad():
        ref = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0]).distribution.logits
        got = torch.log_softmax(pol.net(torch.from_numpy(obs))[0], -1)
    assert torch.allclose(ref, got, atol=1e-5)
    # export from the zip path too
    pt = export_sb3(z, tmp_path / "from_zip.pt", contract)
    assert load_policy(pt, contract).meta["source"] == "sb3:ckpt.zip"


def test_sb3_double_scaling_and_extra_layers_are_refused(tmp_path: Path) -> None:
    with pytest.raises(PolicyFileError, match="normalize_images"):
        export_sb3(_ppo(normalize_images=True), tmp_path / "x.pt", make_contract())
    with pytest.raises(PolicyFileError, match="net_arch"):
        export_sb3(_ppo(net_arch=[64]), tmp_path / "y.pt", make_contract())
    m = _ppo(normalize_images=True)
    z = tmp_path / "n.zip"
    m.save(z)
    with pytest.raises(PolicyFileError, match="normalize_images"):
        stamp_sb3_zip(z, make_contract())


def test_contract_mismatch_is_refused_naming_the_difference(tmp_path: Path) -> None:
    path = save_policy(tmp_path / "p.pt", DPPONet(), make_contract(), {"note": "x"})
    assert load_policy(path, make_contract()).contract == make_contract()
    with pytest.raises(ContractMismatchError) as e:
        load_policy(path, make_contract(grid=ActionGrid(step_m=0.5)))
    assert e.value.differences == ["grid.step_m: policy 0.4, here 0.5"]
    with pytest.raises(ContractMismatchError, match="motion: policy 'step', here 'rc'"):
        load_policy(path, make_contract(motion="rc", rc_period_s=0.5))
    with pytest.raises(ContractMismatchError, match=r"view\.size: policy 128, here 96"):
        load_policy(path, make_contract(view=ViewContract(size=96)))
    assert contract_diff(make_contract(), make_contract()) == []


def test_missing_and_foreign_files_fail_clearly(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.pt.*expected a \.pt"):
        load_policy(tmp_path / "nope.pt", make_contract())
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not torch")
    with pytest.raises(PolicyFileError, match="not a policy file"):
        load_policy(junk, make_contract())
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(PolicyFileError, match="not a mavnav-policy file"):
        load_policy(other, make_contract())


def test_contract_and_meta_must_be_json(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="JSON"):
        save_policy(tmp_path / "p.pt", DPPONet(), make_contract(), {"bad": object()})
    # The stored contract is plain JSON data.
    path = save_policy(tmp_path / "q.pt", DPPONet(), make_contract(motion="rc", rc_period_s=0.5))
    blob = torch.load(path, weights_only=True)
    json.dumps(blob["contract"])
    assert blob["contract"]["rc"]["period_s"] == 0.5


def test_mirror_average_is_left_right_symmetric_and_kept_in_the_file(tmp_path: Path) -> None:
    grid = ActionGrid()
    assert [grid.decode(grid.mirror(a)).yaw_deg for a in range(49)] == [
        -grid.decode(a).yaw_deg for a in range(49)
    ]
    assert [grid.decode(grid.mirror(a)).climb_cm for a in range(49)] == [
        grid.decode(a).climb_cm for a in range(49)
    ]
    torch.manual_seed(0)
    net = DPPONet()
    plain = load_policy(save_policy(tmp_path / "plain.pt", net, make_contract()))
    sym = load_policy(save_policy(tmp_path / "sym.pt", net, make_contract(), mirror_average=True))
    assert (plain.mirror_average, sym.mirror_average) == (False, True)
    rng = np.random.default_rng(3)
    mirror = [grid.mirror(a) for a in range(49)]
    asym = 0.0
    for _ in range(4):
        v = rng.integers(0, 256, (128, 128), dtype=np.uint8)
        flipped = np.ascontiguousarray(v[:, ::-1])
        # Seen in a mirror, every move's probability goes to its mirror move.
        np.testing.assert_allclose(sym.probs(flipped)[mirror], sym.probs(v), rtol=1e-5, atol=1e-7)
        asym = max(asym, float(np.abs(plain.probs(flipped)[mirror] - plain.probs(v)).max()))
        assert sym.probs(v).sum() == pytest.approx(1.0, abs=1e-5)
    assert asym > 1e-4  # a random network is not symmetric by itself
    # A version-1 file (before mirror_average existed) still loads, acting as it always did.
    blob = torch.load(tmp_path / "plain.pt", weights_only=True)
    blob["format_version"] = 1
    del blob["mirror_average"]
    torch.save(blob, tmp_path / "v1.pt")
    old = load_policy(tmp_path / "v1.pt", make_contract())
    assert not old.mirror_average and np.array_equal(old.probs(v), plain.probs(v))
    blob["format_version"] = 99
    torch.save(blob, tmp_path / "v99.pt")
    with pytest.raises(PolicyFileError, match="format version 99, this build reads 1, 2"):
        load_policy(tmp_path / "v99.pt", make_contract())


def _corridor_view(free_cols: slice, free_rows: slice = slice(None)) -> np.ndarray:
    v = np.full((128, 128), 230, dtype=np.uint8)  # near everywhere
    v[free_rows, free_cols] = 0  # far
    return v


def test_heuristic_steers_to_the_free_space_centre() -> None:
    h = HeuristicPolicy()
    a, p = h.act(_corridor_view(slice(54, 74)))
    assert a == 24 and int(np.argmax(p)) == 24 and abs(float(p.sum()) - 1) < 1e-5
    a, _ = h.act(_corridor_view(slice(100, 128)))
    assert a % 7 > 3 and a // 7 == 3  # free on the right: turn right (cw), level
    a, _ = h.act(_corridor_view(slice(0, 28)))
    assert a % 7 < 3
    a, _ = h.act(_corridor_view(slice(54, 74), slice(0, 30)))
    assert a // 7 < 3  # free space high: climb
    # Nothing free: turn hard towards the farther half.
    v = np.full((128, 128), 250, dtype=np.uint8)
    v[:, 64:] = 200
    a, _ = h.act(v)
    assert a == 3 * 7 + 6
