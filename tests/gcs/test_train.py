"""``python -m gcs train``: short real runs on spawned local workers and remote Zenoh workers.

The env is the registered toy env (tests/gcs/test_train_env.py) so a run of a few hundred steps
takes seconds; the worker-protocol tests against the real simulator are in tests/sim/test_worker.py.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import subprocess
import threading
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import zenoh
from stable_baselines3 import PPO
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from gcs.policy.files import CONTRACT_MEMBER, load_policy, make_contract
from gcs.train.config import TrainConfig
from gcs.train.policy import trainable_names
from gcs.train.remote import wait_for_workers
from gcs.train.trainer import TrainResult, train
from shared.transport import ZenohOptions, wait_until
from tests.conftest import Procs, zenoh_flags
from tests.gcs.test_train_env import ENV_ID

CFG: dict[str, Any] = dict(
    env_id=ENV_ID,
    env_kwargs={"max_steps": 40},
    workers=2,
    n_steps=64,
    batch_size=128,
    n_epochs=2,
    total_steps=512,
    checkpoint_every=128,
    target_kl=None,
)
TAGS = {
    "charts/episodic_return",
    "charts/episodic_return_scaled",
    "charts/episodic_length",
    "charts/safe_flight_m",
    "charts/progress",
    "charts/SPS",
    "charts/learning_rate",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/clipfrac",
    "time/collect_s",
    "time/update_s",
    "time/update_threads",
}


def scalars(out: Path) -> EventAccumulator:
    ea = EventAccumulator(str(out / "tb"), size_guidance={"scalars": 0})
    ea.Reload()
    return ea


def adam_steps(ckpt: Path) -> int:
    """Adam's step count of the first parameter in an SB3 checkpoint (how many updates it has seen)."""
    with zipfile.ZipFile(ckpt) as zf, zf.open("policy.optimizer.pth") as f:
        state = torch.load(f, map_location="cpu", weights_only=True)["state"]
    return int(state[min(state)]["step"])


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> TrainResult:
    return train(TrainConfig(**CFG), tmp_path_factory.mktemp("short"), progress=False)


def test_short_run_writes_checkpoint_tensorboard_and_policy(short_run: TrainResult) -> None:
    out = short_run.out
    assert short_run.steps == 512 and short_run.episodes > 5
    ckpt = out / "checkpoints" / "latest.zip"
    assert ckpt == short_run.checkpoint and ckpt.is_file()
    assert len(list((out / "checkpoints").glob("step_*.zip"))) >= 2
    assert not list((out / "checkpoints").glob("*.tmp"))
    model = PPO.load(ckpt, device="cpu")
    assert model.num_timesteps == 512
    meta = model.mavnav_train  # type: ignore[attr-defined]  # set by the trainer, saved in SB3's data
    assert meta["contract"] == make_contract(motion="step")
    assert meta["config"]["n_steps"] == 64
    with zipfile.ZipFile(ckpt) as zf:
        assert CONTRACT_MEMBER in zf.namelist()
    # Both the checkpoint and the exported policy file load with the contract check on.
    load_policy(ckpt, expected_contract=make_contract(motion="step"))
    pol = load_policy(out / "policy.pt", expected_contract=make_contract(motion="step"))
    assert pol.meta["steps"] == 512
    ea = scalars(out)
    assert set(ea.Tags()["scalars"]) >= TAGS
    with open(out / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == short_run.episodes
    r = rows[0]
    assert float(r["return_scaled"]) == pytest.approx(float(r["return_raw"]) * 0.01)
    raw = [e.value for e in ea.Scalars("charts/episodic_return")]
    assert raw[0] == pytest.approx(float(r["return_raw"]), rel=1e-5)  # raw, not scaled, is what is logged
    assert "hyperparameters" in str(ea.Tags().get("tensors", [])) or (out / "runs.jsonl").is_file()
    assert "commit" in (out / "runs.jsonl").read_text()


def test_the_update_runs_on_every_cpu_and_collection_keeps_its_threads(short_run: TrainResult) -> None:
    # The workers wait while the learner updates, so the update takes every core
    # (update_threads=0); collection goes back to torch_threads.
    assert TrainConfig().update_threads == 0
    threads = [e.value for e in scalars(short_run.out).Scalars("time/update_threads")]
    assert threads and set(threads) == {float(os.cpu_count() or 1)}
    assert torch.get_num_threads() == TrainConfig().torch_threads
    assert short_run.collect_s > 0 and short_run.update_s > 0
    assert short_run.collect_s + short_run.update_s <= short_run.wall_s


def test_numbered_checkpoints_kept_newest_k_or_all(short_run: TrainResult, tmp_path: Path) -> None:
    from gcs.train.checkpoint import save_checkpoint

    assert len(list((short_run.out / "checkpoints").glob("step_*.zip"))) == 3  # the default keep
    model = PPO.load(short_run.out / "checkpoints" / "latest.zip", device="cpu")
    meta = model.mavnav_train  # type: ignore[attr-defined]  # set by the trainer
    for keep, out in ((0, tmp_path / "all"), (2, tmp_path / "two")):
        for steps in (100, 200, 300, 400):
            model.num_timesteps = steps
            save_checkpoint(model, out, meta["contract"], meta, keep=keep)
        names = sorted(p.name for p in (out / "checkpoints").glob("step_*.zip"))
        want = [f"step_{n:09d}.zip" for n in (100, 200, 300, 400)]
        assert names == (want if keep == 0 else want[-keep:])
        assert PPO.load(out / "checkpoints" / "latest.zip", device="cpu").num_timesteps == 400
    with pytest.raises(ValueError, match="keep_checkpoints"):
        TrainConfig(**{**CFG, "keep_checkpoints": -1}).validate()


def test_same_seed_same_result(short_run: TrainResult, tmp_path: Path) -> None:
    again = train(TrainConfig(**CFG), tmp_path, progress=False)
    a = load_policy(short_run.out / "policy.pt").net.state_dict()
    b = load_policy(again.out / "policy.pt").net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (short_run.out / "episodes.csv").read_text() == (again.out / "episodes.csv").read_text()


def _cli_args(out: Path, total: int) -> list[str]:
    """``python -m gcs train`` on the toy env, small rollouts, a checkpoint every 128 steps."""
    return [
        "-m", "gcs", "train", "--out", str(out), "--env-id", ENV_ID, "--workers", "2",
        "--total-steps", str(total), "--n-steps", "64", "--batch-size", "128", "--n-epochs", "2",
        "--checkpoint-every", "128", "--set", "target_kl=null", "--set", 'env_kwargs={"max_steps": 40}',
        "--no-progress",
    ]  # fmt: skip


def _start_until_first_checkpoint(procs: Procs, args: list[str], out: Path) -> subprocess.Popen[bytes]:
    p = procs.start(*args, name="train")
    latest = out / "checkpoints" / "latest.json"
    assert wait_until(lambda: latest.is_file() or p.poll() is not None, 120.0, poll_s=0.05), Procs.output(p)
    return p


def test_kill_9_then_resume_continues_steps_optimiser_and_schedule(tmp_path: Path, procs: Procs) -> None:
    out = tmp_path / "run"
    total = 1024
    args = _cli_args(out, total)
    p = _start_until_first_checkpoint(procs, args, out)
    p.kill()
    p.wait(10)
    ckpt = out / "checkpoints" / "latest.zip"
    m0 = PPO.load(ckpt, device="cpu")
    s = int(m0.num_timesteps)
    assert 0 < s < total, "the run finished before it could be killed"
    adam0 = adam_steps(ckpt)
    assert adam0 == 2 * s // 128  # 2 epochs x 1 minibatch per 128-step rollout

    # Same actions for the same observations: the checkpoint, the SB3 loader and the policy file agree.
    obs = np.random.default_rng(1).integers(0, 256, size=(6, 1, 128, 128), dtype=np.uint8)
    sb3_actions, _ = m0.predict(obs, deterministic=True)
    pol = load_policy(ckpt, expected_contract=make_contract(motion="step"))
    assert [pol.act(o[0])[0] for o in obs] == [int(a) for a in sb3_actions]

    p2 = procs.start(*args, "--resume", name="resume")
    assert Procs.wait_exit(p2, 180) == 0, Procs.output(p2)
    m1 = PPO.load(ckpt, device="cpu")
    assert m1.num_timesteps == total
    # Adam's moments and step count were loaded, not restarted.
    assert adam_steps(ckpt) == adam0 + 2 * (total - s) // 128
    # The linear lr schedule ran on from the checkpoint: lr(k) = lr0 * (1 - k / total) at every update.
    lr0 = TrainConfig().learning_rate
    lrs = scalars(out).Scalars("charts/learning_rate")
    assert {e.step for e in lrs} >= set(range(s + 128, total + 1, 128))
    for e in lrs:
        assert e.value == pytest.approx(lr0 * (1 - e.step / total), rel=1e-4, abs=1e-9)


def test_sigterm_ends_a_run_like_ctrl_c(tmp_path: Path, procs: Procs) -> None:
    out = tmp_path / "run"
    p = _start_until_first_checkpoint(procs, _cli_args(out, 100_000), out)
    p.terminate()
    assert Procs.wait_exit(p, 30) == 130, Procs.output(p)
    out_text = Procs.output(p)
    assert "interrupted (SIGTERM): the last checkpoint is " in out_text and "--resume" in out_text, out_text


def test_an_interrupt_before_the_first_checkpoint_says_there_is_nothing_to_resume(
    tmp_path: Path, procs: Procs
) -> None:
    out = tmp_path / "run"
    args = _cli_args(out, 100_000)
    args[args.index("--checkpoint-every") + 1] = "1000000"
    p = procs.start(*args, name="train")
    # Logged once the workers are up and the model is built: the run is in learn() from here.
    started = wait_until(lambda: "train layers" in Procs.output(p) or p.poll() is not None, 120.0)
    assert started, Procs.output(p)
    p.terminate()
    assert Procs.wait_exit(p, 30) == 130, Procs.output(p)
    assert "before the first checkpoint: nothing to resume" in Procs.output(p), Procs.output(p)
    assert not (out / "checkpoints" / "latest.zip").exists()


def test_policy_export_writes_a_checkpoint_as_the_flying_file(short_run: TrainResult, tmp_path: Path) -> None:
    from gcs.__main__ import main

    assert short_run.checkpoint is not None
    out = tmp_path / "picked.pt"
    assert main(["policy-export", str(short_run.checkpoint), "--out", str(out)]) == 0
    src = load_policy(short_run.checkpoint, expected_contract=None)
    pol = load_policy(out, expected_contract=src.contract)
    assert pol.meta["steps"] == short_run.steps and pol.meta["exported_from"] == short_run.checkpoint.name
    obs = np.random.default_rng(2).integers(0, 256, size=(5, 128, 128), dtype=np.uint8)
    assert [pol.act(o)[0] for o in obs] == [src.act(o)[0] for o in obs] and not pol.mirror_average
    # From a policy file too, here to the mirror-averaged variant: same network, symmetric acting.
    sym = tmp_path / "picked-mirror.pt"
    assert main(["policy-export", str(out), "--out", str(sym), "--mirror-average"]) == 0
    sym_pol = load_policy(sym, expected_contract=src.contract)
    assert sym_pol.mirror_average and sym_pol.meta["steps"] == short_run.steps
    assert all(
        torch.equal(a, b)
        for a, b in zip(
            sym_pol.net(torch.from_numpy(obs[:, None])), pol.net(torch.from_numpy(obs[:, None])), strict=True
        )
    )
    # A missing checkpoint is refused at start with the path.
    assert main(["policy-export", str(tmp_path / "none.zip"), "--out", str(out)]) == 2


def test_frozen_layers_stay_frozen(short_run: TrainResult, tmp_path: Path) -> None:
    init = short_run.out / "policy.pt"
    cfg = TrainConfig(
        **{
            **CFG,
            "workers": 1,
            "batch_size": 64,
            "total_steps": 256,
            "init": str(init),
            "train_layers": "last2",
        }
    )
    res = train(cfg, tmp_path, progress=False, in_process=True)
    before = load_policy(init).net.state_dict()
    after = load_policy(res.out / "policy.pt").net.state_dict()
    trained = ("trunk.fc.2.", "trunk.fc.4.", "action_net.", "value_net.")
    for k in before:
        if k.startswith(trained):
            assert not torch.equal(before[k], after[k]), f"{k} should have trained"
        else:
            assert torch.equal(before[k], after[k]), f"{k} should be frozen"


def test_train_layer_specs_are_checked(short_run: TrainResult) -> None:
    policy = PPO.load(short_run.out / "checkpoints" / "latest.zip", device="cpu").policy
    assert trainable_names(policy, "heads") == ["action_net", "value_net"]
    assert len(trainable_names(policy, "all")) == 7 + 2
    with pytest.raises(ValueError, match="unknown layers"):
        trainable_names(policy, "fc9")
    with pytest.raises(ValueError, match="unknown training config keys"):
        TrainConfig.from_dict({"train_layer": "last2"})  # a typo must not be silently ignored


def test_remote_training_survives_a_lost_worker(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    pool = "trainpool"
    ps = [
        procs.start(
            "-m", "sim", "worker", "--pool", pool, "--index", str(i), "--env-id", ENV_ID, "--max-steps", "40",
            *zenoh_flags(zenoh_endpoint, False), name=f"w{i}",
        )
        for i in range(3)
    ]  # fmt: skip
    wait_for_workers(hub, pool, 3, timeout_s=60.0)
    csv_path = tmp_path / "episodes.csv"

    def kill_when_running() -> None:
        if wait_until(lambda: csv_path.is_file() and csv_path.read_text().count("\n") > 3, 60.0, poll_s=0.02):
            ps[0].kill()

    killer = threading.Thread(target=kill_when_running, daemon=True)
    killer.start()
    cfg = TrainConfig(**{**CFG, "workers": 0, "remote_workers": 2, "pool": pool, "worker_timeout_s": 3.0})
    with caplog.at_level("WARNING", logger="gcs.train.remote"):
        res = train(
            cfg, tmp_path, progress=False, zenoh_opts=ZenohOptions(connect=[zenoh_endpoint], multicast=False)
        )
    killer.join(5)
    assert ps[0].poll() is not None, "the worker was never killed"
    assert res.steps == 512
    assert "replacing it with spare worker 2" in caplog.text


def test_cli_reads_the_config_file_then_flags(tmp_path: Path) -> None:
    from gcs.__main__ import main
    from gcs.commands.train import add_arguments, build_config
    from tests.conftest import REPO

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        ["--config", str(REPO / "configs/train/meta.yaml"), "--out", str(tmp_path), "--workers", "3",
         "--set", "bf16=false", "--arena", "hallway", "--train-layers", "last2", "--keep-checkpoints", "0"]
    )  # fmt: skip
    cfg = build_config(args)
    assert (cfg.workers, cfg.bf16, cfg.train_layers, cfg.keep_checkpoints) == (3, False, "last2", 0)
    assert cfg.env_kwargs == {"arena": "hallway", "mode": "step", "max_steps": 1000, "randomisation": "train"}
    assert cfg.total_steps == 2_000_000  # from the file
    assert main(["train", "--out", str(tmp_path), "--set", "n_step=5"]) == 2  # a typo is refused
    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 3  # nothing to resume


def test_train_help_states_each_config_fields_default() -> None:
    from gcs.commands.train import add_arguments
    from gcs.train.config import TrainConfig
    from tests.gcs.help_defaults import assert_help_states_defaults, help_lines

    n = assert_help_states_defaults(add_arguments, TrainConfig)
    assert n == len(dataclasses.fields(TrainConfig)) == 35
    lines = help_lines(add_arguments)
    assert lines["--worker-timeout"] == lines["--worker-timeout-s"]  # the old spelling still works
    assert "{depth,rgb}" in lines["--obs"] and "(default: 200000)" in lines["--total-steps"]
    for flag in ("--config", "--out", "--resume", "--set", "--arena", "--density", "--mode", "--device"):
        assert flag in lines


def test_train_flags_land_in_their_config_fields(tmp_path: Path) -> None:
    from gcs.commands.train import add_arguments, build_config

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = build_config(parser.parse_args(["--out", str(tmp_path)]))
    assert cfg == TrainConfig()  # no flag, no file: the class's defaults
    args = parser.parse_args(
        ["--out", str(tmp_path), "--worker-timeout", "3", "--no-bf16", "--learning-rate", "1e-4",
         "--target-kl", "0.05", "--obs", "rgb", "--set", "n_epochs=9", "--n-epochs", "7", "--mode", "rc",
         "--env-kwargs", '{"arena": "testbed"}', "--init", "w.pt", "--exp-name", "e1"]
    )  # fmt: skip
    cfg = build_config(args)
    assert (cfg.worker_timeout_s, cfg.bf16, cfg.learning_rate, cfg.target_kl) == (3.0, False, 1e-4, 0.05)
    # A flag wins over --set (n_epochs).
    assert (cfg.obs, cfg.n_epochs, cfg.init, cfg.exp_name) == ("rgb", 7, "w.pt", "e1")
    assert cfg.env_kwargs == {"arena": "testbed", "mode": "rc"}
    with pytest.raises(ValueError, match="batch_size >= 2"):
        build_config(parser.parse_args(["--batch-size", "1"]))  # validated as before
