"""View contract versions across the stack: policy files, the pilot, training, evaluation, fly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from gcs.depth import make_backend
from gcs.evaluation.runner import backend_view
from gcs.pilot.pipeline import Frame, Pipeline
from gcs.policy.files import PolicyFileError, load_policy, make_contract, save_policy
from gcs.policy.net import DPPONet
from gcs.train.config import TrainConfig
from gcs.train.estimated import PilotView, make_estimated_env
from gcs.train.trainer import train
from shared.camera import encode_jpeg
from shared.view import DEFAULT_CONTRACT, FAR_REF_CONTRACT, ViewContractError

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "models" / "policy" / "dppo.pt"


@pytest.fixture(scope="module")
def student() -> Any:
    return make_backend("student", threads=1)


def _v2_policy(tmp_path: Path) -> Path:
    return save_policy(tmp_path / "v2.pt", DPPONet(), make_contract(view=FAR_REF_CONTRACT))


def test_the_shipped_file_predates_versions_and_loads_as_version_1() -> None:
    stored = torch.load(SHIPPED, map_location="cpu", weights_only=True)["contract"]["view"]
    assert "version" not in stored  # written before the view contract had versions
    pol = load_policy(SHIPPED, make_contract())  # the fly-side contract, version 1
    assert pol.view == DEFAULT_CONTRACT and pol.contract["view"]["version"] == 1


def test_a_view_version_this_build_does_not_know_is_refused_by_name(tmp_path: Path) -> None:
    contract = make_contract()
    contract["view"] = {**contract["view"], "version": 3}
    path = save_policy(tmp_path / "v3.pt", DPPONet(), contract)
    with pytest.raises(
        PolicyFileError, match=r"v3\.pt: view contract version 3: this build makes and reads versions 1, 2"
    ):
        load_policy(path, None)


def test_a_version_2_policy_is_refused_on_relative_depth_before_flight(tmp_path: Path, student: Any) -> None:
    pol = load_policy(_v2_policy(tmp_path), make_contract(view=FAR_REF_CONTRACT))
    assert pol.view == FAR_REF_CONTRACT
    with pytest.raises(ViewContractError, match=r"depth backend 'student'.* gives inverse depth"):
        Pipeline(student, pol)
    with pytest.raises(ViewContractError, match="needs metric depth"):
        PilotView(student, view=FAR_REF_CONTRACT)
    with pytest.raises(ViewContractError, match="needs metric depth"):
        backend_view(student, (320, 240), 85, FAR_REF_CONTRACT)
    # Version 1 on the same backend flies: the pilot makes its view from a frame.
    pipe = Pipeline(student, load_policy(SHIPPED, make_contract()))
    assert pipe.view == DEFAULT_CONTRACT
    rgb = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    assert pipe.decide(Frame(encode_jpeg(rgb, 85), None, 0, 1)) is not None


def test_fly_refuses_a_version_2_policy_on_the_relative_student_in_one_line(tmp_path: Path) -> None:
    relative = REPO / "models" / "student" / "student.safetensors"
    argv = ["fly", "--policy", str(_v2_policy(tmp_path)), "--depth", "student"]
    argv += ["--depth-model", str(relative)]
    r = subprocess.run(
        [sys.executable, "-m", "gcs", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "view contract version 2" in r.stderr and "--depth student gives inverse depth" in r.stderr
    assert "Traceback" not in r.stderr


def test_the_default_student_of_a_version_2_view_is_the_metric_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from gcs.assets import shipped_metric_student
    from gcs.depth import DepthOptions

    monkeypatch.delenv("MAVNAV_STUDENT_MODEL", raising=False)
    metric = DepthOptions().build("student", metric=True)
    assert metric.kind == "metric" and metric.path == shipped_metric_student()  # type: ignore[attr-defined]
    assert DepthOptions().build("student").kind == "inverse"
    # A student named by the user is theirs, even for a version-2 view (then refused, if relative).
    named = REPO / "models" / "student" / "student.safetensors"
    assert DepthOptions(model=named).build("student", metric=True).kind == "inverse"


def test_eval_flies_a_version_2_policy_in_a_version_2_env(tmp_path: Path) -> None:
    from gcs.evaluation.runner import EvalSpec, needs_metric_depth, resolve_policies

    v2 = str(_v2_policy(tmp_path))
    spec = resolve_policies(EvalSpec(policies=[v2, "heuristic"]))
    assert spec.env_kwargs["view_version"] == 2 and needs_metric_depth(spec)
    # Asked for explicitly: as asked (the contract check then speaks); v1 alone: the default env.
    assert resolve_policies(EvalSpec(policies=[v2], env_kwargs={"view_version": 1})).env_kwargs == {
        "view_version": 1
    }
    assert "view_version" not in resolve_policies(EvalSpec(policies=[str(SHIPPED)])).env_kwargs
    with pytest.raises(ValueError, match="different view contract versions"):
        resolve_policies(EvalSpec(policies=[v2, str(SHIPPED)]))


def test_the_env_names_its_view_version_and_refuses_what_cannot_go_together(student: Any) -> None:
    env = gym.make("sim:MavNav-v0", arena="hallway", seed=0, view_version=2)
    try:
        assert env.unwrapped.policy_settings().view == FAR_REF_CONTRACT  # type: ignore[attr-defined]
        with pytest.raises(ViewContractError, match="needs metric depth"):
            make_estimated_env(env, {"depth": "student"})
    finally:
        env.close()
    with pytest.raises(ValueError, match="error model imitates relative depth"):
        gym.make("sim:MavNav-v0", arena="hallway", view_version=2, randomisation="train")
    with pytest.raises(ValueError, match="version 3"):
        gym.make("sim:MavNav-v0", arena="hallway", view_version=3)


def test_the_metric_student_trains_and_flies_version_2_views_alike(tmp_path: Path) -> None:
    """Training's wrapped env, the evaluation's view and the pilot's make one version-2 view of a frame."""
    from gcs.assets import shipped_metric_student

    metric = make_backend("student", shipped_metric_student(), threads=1)
    env = gym.make("sim:MavNav-v0", arena="hallway", seed=0, view_version=2)
    try:
        wrapped = make_estimated_env(env, {"depth": "student", "model": str(shipped_metric_student())})
        obs, _ = wrapped.reset(seed=0)
        rgb, _ = env.unwrapped.render_rgbd(320, 240)  # type: ignore[attr-defined]
    finally:
        env.close()
    np.testing.assert_array_equal(obs[0], PilotView(metric, view=FAR_REF_CONTRACT)(rgb))
    pipe = Pipeline(metric, load_policy(_v2_policy(tmp_path), make_contract(view=FAR_REF_CONTRACT)))
    decided = pipe.decide(Frame(encode_jpeg(rgb, 85), None, 0, 1))
    assert decided is not None
    np.testing.assert_array_equal(obs[0], decided.view_u8)


def test_training_on_a_version_2_env_stamps_version_2(tmp_path: Path) -> None:
    cfg = TrainConfig(
        env_kwargs={"arena": "hallway", "mode": "step", "max_steps": 30, "view_version": 2},
        workers=1,
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        total_steps=32,
        checkpoint_every=32,
        target_kl=None,
    )
    res = train(cfg, tmp_path, progress=False)
    assert res.policy is not None
    pol = load_policy(res.policy, make_contract(view=FAR_REF_CONTRACT))
    assert pol.view.version == 2
