"""A policy trained with another step length is stamped with it, flown with it, or refused by name.

The contract used to be made from defaults (``make_contract(motion="step")``): a run trained with
``step_m=0.5`` was stamped 0.4 and flown with 0.4 steps without a word. It now comes from the env
instance's ``policy_settings()`` (``gcs.policy.files.contract_from_settings``).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.evaluation.runner import EvalSpec, evaluate, resolve_step_m
from gcs.policy.files import ContractMismatchError, load_policy, make_contract, save_policy
from gcs.policy.net import DPPONet
from gcs.train.config import TrainConfig
from gcs.train.trainer import EnvConfigError, train
from shared.grid import ActionGrid
from tests.conftest import REPO
from tests.gcs.test_train_env import ENV_ID


@pytest.fixture(scope="module")
def half_metre_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = TrainConfig(
        env_id=ENV_ID,
        env_kwargs={"max_steps": 40, "step_m": 0.5},
        workers=1,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        total_steps=192,
        checkpoint_every=64,
        target_kl=None,
    )
    out = tmp_path_factory.mktemp("step05")
    train(cfg, out, progress=False, in_process=True)
    return out


@pytest.mark.timeout(180)
def test_the_contract_says_the_step_the_env_flew(half_metre_run: Path) -> None:
    pol = load_policy(half_metre_run / "policy.pt")
    assert pol.contract["grid"]["step_m"] == 0.5
    ckpt = sorted((half_metre_run / "checkpoints").glob("step_*.zip"))[-1]
    assert load_policy(ckpt).contract["grid"]["step_m"] == 0.5
    # And it is refused where 0.4 m steps would be flown, naming the difference.
    with pytest.raises(ContractMismatchError) as e:
        load_policy(half_metre_run / "policy.pt", make_contract())
    assert e.value.differences == ["grid.step_m: policy 0.5, here 0.4"]


@pytest.mark.timeout(180)
def test_eval_flies_the_policy_and_the_baselines_with_its_step(half_metre_run: Path) -> None:
    spec = EvalSpec(
        arenas=[("toy", "medium")],
        policies=[str(half_metre_run / "policy.pt"), "random"],
        runs=2,
        cap_m=20.0,
        env_id=ENV_ID,
    )
    assert resolve_step_m(spec).step_m == 0.5
    records, _ = evaluate(spec)
    assert {r.policy for r in records} == {half_metre_run.name, "random"}
    for r in records:
        legs = [math.dist(a, b) for a, b in zip(r.path, r.path[1:], strict=False)]
        assert legs and all(abs(d - 0.5) < 0.01 for d in legs), (r.policy, legs[:5])


@pytest.mark.timeout(180)
def test_eval_refuses_another_step_and_mixed_steps(half_metre_run: Path, tmp_path: Path) -> None:
    trained = str(half_metre_run / "policy.pt")
    spec = EvalSpec(arenas=[("toy", "medium")], policies=[trained], runs=1, cap_m=5.0, env_id=ENV_ID)
    with pytest.raises(ContractMismatchError, match=r"grid\.step_m: policy 0\.5, here 0\.4"):
        evaluate(EvalSpec(**{**spec.__dict__, "step_m": 0.4}))
    default = save_policy(tmp_path / "p04.pt", DPPONet(), make_contract())
    with pytest.raises(ValueError, match="different step lengths"):
        resolve_step_m(EvalSpec(**{**spec.__dict__, "policies": [trained, str(default)]}))


def test_a_bad_env_setting_is_refused_before_the_run_directory_exists(tmp_path: Path) -> None:
    cfg = TrainConfig(env_id=ENV_ID, env_kwargs={"stepm": 0.5}, workers=1)
    with pytest.raises(EnvConfigError, match="unexpected keyword argument 'stepm'"):
        train(cfg, tmp_path / "run", progress=False, in_process=True)
    assert not (tmp_path / "run").exists()


@pytest.mark.timeout(120)
def test_fly_refuses_a_policy_of_another_step_and_names_the_flag(tmp_path: Path) -> None:
    p = save_policy(tmp_path / "p05.pt", DPPONet(), make_contract(grid=ActionGrid(step_m=0.5)))
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "fly", "--policy", str(p), "--depth", "sim-truth"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=100,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "grid.step_m: policy 0.5, here 0.4 (fly it with --step-m 0.5)" in r.stderr, r.stderr
