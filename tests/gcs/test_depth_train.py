"""The student's training pieces: the protocol's metrics, the loss, the error-model fit, the command."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from gcs.depth.error_model import fit_error_model
from gcs.depth.metrics import align_scale_shift, score_frame
from gcs.depth.train import constant_prior, metric_loss, ssi_loss

RNG = np.random.default_rng(0)


def _room(h: int = 96, w: int = 128) -> np.ndarray:
    """Metric depth of a simple scene: a floor getting farther to the horizon, a wall, a box."""
    rows = np.arange(h, dtype=np.float32)[:, None]
    depth = np.full((h, w), 6.0, np.float32)
    floor = rows > h / 2
    depth = np.where(floor, np.minimum(6.0, 1.0 * (h / 2) / np.maximum(rows - h / 2, 1.0)) + 0.5, depth)
    x0 = int(RNG.integers(10, w - 40))
    depth[20:70, x0 : x0 + 30] = float(RNG.uniform(1.0, 3.0))
    return depth.astype(np.float32)


def test_alignment_and_scores() -> None:
    p = RNG.uniform(0, 1, (50, 60))
    s, t = align_scale_shift(p, 3.0 * p - 0.5)
    assert s == pytest.approx(3.0) and t == pytest.approx(-0.5)
    depth = _room()
    perfect = score_frame(2.0 / depth + 7.0, depth)
    assert perfect.abs_rel == pytest.approx(0.0, abs=1e-6) and perfect.delta1 == 1.0
    flat = score_frame(np.ones_like(depth), depth)
    assert flat.abs_rel > 0.2 and flat.delta1 < perfect.delta1
    # Predictions at half resolution are scored at the truth's.
    half = cv2.resize(1.0 / depth, (64, 48), interpolation=cv2.INTER_AREA)
    assert score_frame(half, depth).abs_rel < 0.1


def test_ssi_loss_is_scale_shift_invariant_but_not_sign_blind() -> None:
    t = torch.rand(3, 24, 32) + 0.1
    m = torch.ones_like(t, dtype=torch.bool)
    same, _ = ssi_loss(5 * t + 2, t, m)
    flipped, _ = ssi_loss(-t, t, m)
    assert float(same) < 1e-5 and float(flipped) > 1.0


def test_metric_loss_sees_the_scale() -> None:
    t = torch.rand(3, 24, 32) + 0.1
    m = torch.ones_like(t, dtype=torch.bool)
    exact, parts = metric_loss(t, t, m)
    assert float(exact) < 1e-5 and parts["log_l1"] < 1e-6
    # Twice as near everywhere: the shape terms see nothing, the scale term log 2.
    double, parts = metric_loss(2 * t, t, m)
    assert parts["ssi_l1"] < 1e-5 and parts["log_l1"] == pytest.approx(np.log(2.0), rel=1e-4)
    assert float(double) == pytest.approx(np.log(2.0), rel=1e-3)
    # Masked pixels cost nothing.
    m2 = m.clone()
    m2[:, :, :16] = False
    wrong = t.clone()
    wrong[:, :, :16] *= 10
    assert metric_loss(wrong, t, m2)[1]["log_l1"] < 1e-6


def test_read_far_weight_costs_only_reading_near_pixels_far() -> None:
    # Left half 1 m away (near), right half 5 m (far); inverse depth in 1/m.
    t = torch.full((2, 8, 16), 1.0 / 5.0)
    t[:, :, :8] = 1.0
    m = torch.ones_like(t, dtype=torch.bool)
    base = metric_loss(t / 2, t, m)[0]
    # Everything read twice as far: the near half adds log 2 over half the pixels, times the weight.
    far, parts = metric_loss(t / 2, t, m, read_far_weight=3.0)
    assert parts["read_far"] == pytest.approx(0.5 * np.log(2.0), rel=1e-4)
    assert float(far - base) == pytest.approx(3.0 * 0.5 * np.log(2.0), rel=1e-3)
    # Read twice as near: nothing extra (one-sided); and far pixels read far cost nothing extra.
    assert metric_loss(2 * t, t, m, read_far_weight=3.0)[1]["read_far"] == 0.0
    far_only = t.clone()
    far_only[:, :, 8:] /= 2
    assert metric_loss(far_only, t, m, read_far_weight=3.0)[1]["read_far"] == 0.0
    # The term is absent where its weight is 0 (the default: the shipped students' loss).
    assert "read_far" not in metric_loss(t / 2, t, m)[1]


def test_unaligned_scores_count_the_scale() -> None:
    # Not _room(): its draws from the module's generator would move the later tests' scenes.
    depth = np.linspace(0.5, 6.0, 96 * 128, dtype=np.float32).reshape(96, 128)
    assert score_frame(1.0 / depth, depth, align=False).abs_rel == pytest.approx(0.0, abs=1e-6)
    # Everything read 1.5 times nearer: aligned, perfect; as it is, AbsRel 1/3, no pixel within 1.25.
    near = score_frame(1.5 / depth, depth, align=False)
    assert near.abs_rel == pytest.approx(1 / 3, abs=1e-3) and near.delta1 == 0.0
    assert score_frame(1.5 / depth, depth).abs_rel == pytest.approx(0.0, abs=1e-6)


def test_constant_prior_is_a_map() -> None:
    inv = np.stack([1.0 / _room() for _ in range(8)])[:, ::2, ::2]
    prior = constant_prior(inv, np.ones(inv.shape, bool))
    assert prior.shape == inv.shape[1:] and (prior > 0).all()


def test_error_model_recovers_known_distortion() -> None:
    frames, preds = [], []
    for _ in range(40):
        depth = _room()
        t = 1.0 / depth
        g = float(np.exp(RNG.normal(0.0, 0.15)))
        a = float(np.exp(RNG.normal(1.0, 0.3)))
        b = float(RNG.normal(0.0, 0.1)) * a * float(np.median(t**g))
        p = a * cv2.GaussianBlur(t, (0, 0), 1.5) ** g + b
        frames.append(depth)
        preds.append(cv2.resize(p.astype(np.float32), (64, 48), interpolation=cv2.INTER_AREA))
    em = fit_error_model(np.stack(preds), np.stack(frames).astype(np.float16))
    assert em.blur_px in (1.5, 2.0)  # the half-resolution output adds its own blur
    assert em.scale_std == pytest.approx(0.3, abs=0.1)
    assert em.gamma_std == pytest.approx(0.15, abs=0.08)
    assert em.shift_std < 0.25
    body = em.estimator()
    assert set(body) == {
        "blur_px",
        "scale_std",
        "shift_std",
        "gamma_std",
        "gamma_mean",
        "noise_std",
        "noise_corr_px",
    }


def test_a_metric_error_model_keeps_the_students_bias() -> None:
    """A metric student's scale and offset mean something: the fit carries their medians."""
    rng = np.random.default_rng(7)  # its own stream: the module RNG's draws are the other tests'
    frames, preds = [], []
    for _ in range(30):
        depth = np.repeat(np.geomspace(8.0, 0.8, 96, dtype=np.float32)[:, None], 128, axis=1)
        depth[30:60, 40:70] = float(rng.uniform(1.0, 3.0))
        t = 1.0 / depth
        a = 1.3 * float(np.exp(rng.normal(0.0, 0.05)))  # reads everything 1.3x nearer
        frames.append(depth)
        preds.append(cv2.resize((a * t + 0.1 * float(np.median(t)) * a).astype(np.float32), (64, 48)))
    metric = fit_error_model(np.stack(preds), np.stack(frames), output="metric")
    body = metric.estimator()
    assert body["output"] == "metric"
    assert body["scale_mean"] == pytest.approx(np.log(1.3), abs=0.06)
    assert body["shift_mean"] == pytest.approx(0.1, abs=0.05)
    relative = fit_error_model(np.stack(preds), np.stack(frames)).estimator()
    assert "output" not in relative and "scale_mean" not in relative
    with pytest.raises(ValueError, match="output must be"):
        fit_error_model(np.stack(preds), np.stack(frames), output="relative")


def test_depth_train_command_end_to_end(tmp_path: Path) -> None:
    """A tiny run of the real command: simulator through gymnasium, training, evaluation, files."""
    from gcs.__main__ import main

    files = {
        "out": tmp_path / "student.safetensors",
        "card": tmp_path / "MODEL_CARD.md",
        "error-model": tmp_path / "error_model.json",
        "report": tmp_path / "report.json",
    }
    argv = [
        "depth-train",
        "--frames",
        "48",
        "--eval-frames",
        "12",
        "--steps",
        "6",
        "--batch",
        "8",
        "--render",
        "160x120",
    ]
    argv += [a for k, v in files.items() for a in (f"--{k}", str(v))] + ["--no-progress"]
    assert main(argv) == 0
    report = json.loads(files["report"].read_text())
    assert set(report["eval"]) == {"hallway", "testbed", "warehouse", "meta (unseen layouts)"}
    assert report["data"]["train_frames"] == 48 and report["span_min"] > 0
    em = json.loads(files["error-model"].read_text())
    assert set(em) == {"estimator"}
    assert (tmp_path / "error_model_fit.json").is_file()
    assert "knows only the simulator" in files["card"].read_text()
    from gcs.depth import make_backend

    assert make_backend("student", files["out"]).estimate(np.zeros((240, 320, 3), np.uint8)).shape == (48, 64)


def test_depth_train_metric_student_and_its_default_paths(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--loss metric writes a metric student, scored as it is too; its default files never
    overwrite the shipped student's."""
    from gcs.__main__ import main
    from gcs.commands import depth_train
    from gcs.depth import make_backend

    monkeypatch.setattr(depth_train, "STUDENT_DIR", tmp_path)
    argv = ["depth-train", "--loss", "metric", "--frames", "32", "--eval-frames", "8", "--steps", "4"]
    argv += ["--batch", "8", "--render", "160x120", "--no-progress"]
    assert main(argv) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "METRIC_MODEL_CARD.md",
        "metric.safetensors",
        "metric_error_model.json",
        "metric_error_model_fit.json",
        "metric_train_report.json",
    ]
    report = json.loads((tmp_path / "metric_train_report.json").read_text())
    assert report["output"] == "metric" and report["span_min"] == pytest.approx(0.05)
    assert set(report["eval"]["hallway"]) == {"student", "prior", "student_unaligned", "near_read_far"}
    assert "as it is" in (tmp_path / "METRIC_MODEL_CARD.md").read_text()
    b = make_backend("student", tmp_path / "metric.safetensors")
    assert b.kind == "metric" and (b.estimate(np.zeros((240, 320, 3), np.uint8)) > 0).all()
    em = json.loads((tmp_path / "metric_error_model.json").read_text())["estimator"]
    assert em["output"] == "metric" and {"scale_mean", "shift_mean"} <= set(em)

    # --errors-only: the error model of the student already there is fitted again (the report
    # and card follow it); the weights stay as they are.
    weights = (tmp_path / "metric.safetensors").read_bytes()
    (tmp_path / "metric_error_model.json").unlink()
    (tmp_path / "METRIC_MODEL_CARD.md").write_text("stale")
    argv = ["depth-train", "--loss", "metric", "--errors-only", "--eval-frames", "8", "--render", "160x120"]
    assert main([*argv, "--no-progress"]) == 0
    again = json.loads((tmp_path / "metric_error_model.json").read_text())["estimator"]
    assert again == em  # the same held-out frames, the same fit
    assert (tmp_path / "metric.safetensors").read_bytes() == weights
    assert "makes its views from the estimate in metres" in (tmp_path / "METRIC_MODEL_CARD.md").read_text()
    refit = json.loads((tmp_path / "metric_train_report.json").read_text())["error_model"]["estimator"]
    assert refit == again
    # A relative fit of a metric student is refused by name.
    assert main(["depth-train", "--errors-only", "--out", str(tmp_path / "metric.safetensors")]) == 2


def test_depth_train_outputs_default_beside_out(tmp_path: Path) -> None:
    """With --out elsewhere, the card, error model and report default beside it: a trial run must
    never write over the shipped student's files (a session-14 probe did, through these defaults)."""
    import argparse

    from gcs.commands import depth_train

    parser = argparse.ArgumentParser()
    depth_train.add_arguments(parser)
    for loss, names in (("ssi", 0), ("metric", 1)):
        args = parser.parse_args(["--loss", loss, "--out", str(tmp_path / "trial.safetensors")])
        depth_train._default_outputs(args)
        for flag in ("--card", "--error-model", "--report"):
            got = getattr(args, flag[2:].replace("-", "_"))
            assert got == tmp_path / depth_train.OUTPUTS[flag][names]
        args = parser.parse_args(["--loss", loss])
        depth_train._default_outputs(args)
        assert args.out == depth_train.STUDENT_DIR / depth_train.OUTPUTS["--out"][names]
        assert args.card.parent == depth_train.STUDENT_DIR


def test_near_read_far_counts_the_near_pixels_a_student_reads_far() -> None:
    from gcs.depth.metrics import near_read_far

    depth = np.full((2, 48, 64), 1.5, np.float32)
    depth[:, :, :32] = 0.8  # the left half near
    pred = 1.0 / depth
    pred[:, :, :32] = 1.0 / (2.0 * 0.8)  # read twice as far there; the right half right
    pred = pred[:, ::2, ::2]  # at half resolution, as a student's output is
    got = near_read_far(pred, depth)
    assert got["0.5-1.0 m"]["read_far"] == pytest.approx(1.0)
    assert got["0.5-1.0 m"]["median_ratio"] == pytest.approx(2.0, rel=0.05)
    assert got["1.0-2.0 m"]["read_far"] == 0.0 and got["1.0-2.0 m"]["median_ratio"] == pytest.approx(
        1.0, rel=0.05
    )
    assert got["0.1-0.5 m"]["pixels"] == 0
    assert got["0.5-1.0 m"]["read_near"] == 0.0 and got["1.0-2.0 m"]["read_near"] == 0.0
    # Read three times as near: read near, not far.
    near = near_read_far(3.0 / depth[:, ::2, ::2], depth)["1.0-2.0 m"]
    assert near["read_near"] == pytest.approx(1.0) and near["read_far"] == 0.0


def test_pilot_frames_are_the_frames_the_pilot_decided_on() -> None:
    """gcs.depth.onpolicy: the pilot's first decision is made at the start pose of layout
    ``seed``; its frame (input, target, truth) is the one depth-train's collector makes there."""
    import gymnasium as gym

    from gcs.assets import shipped_metric_student, shipped_policy
    from gcs.depth.data import frame_sample
    from gcs.depth.onpolicy import collect_pilot
    from gcs.policy.files import load_policy
    from shared.sim_env import ENV_ID, extras

    kw: dict[str, Any] = {"meta": {"corridor_p": 0.4}}
    fs = collect_pilot(
        12,
        5000,
        policy=shipped_policy(),
        student=shipped_metric_student(),
        env_kwargs=kw,
        render_wh=(160, 120),
    )
    assert (
        fs.rgb.shape == (12, 96, 128, 3) and fs.inv.shape == (12, 48, 64) and fs.depth.shape == (12, 96, 128)
    )
    assert fs.mask.mean() > 0.5 and (fs.inv[fs.mask] > 0).all()
    assert len({fs.rgb[i].tobytes() for i in range(12)}) > 6  # it flew: the frames change
    version = load_policy(str(shipped_policy())).view.version
    env = gym.make(ENV_ID, arena="meta", seed=5000, mode="step", view_version=version, **kw)
    try:
        env.reset(seed=5000, options={"start_index": 0})
        rgb, depth = extras(env).render_rgbd(160, 120)
    finally:
        env.close()
    first = frame_sample(rgb, depth, (96, 128))
    assert np.array_equal(first[0], fs.rgb[0]) and np.array_equal(first[1], fs.inv[0])


def test_depth_train_fine_tunes_on_the_pilots_frames(tmp_path: Path) -> None:
    """--init starts from a student file, --pilot-frames adds the pilot's frames; the report and
    card say so, and give how often near pixels are read far."""
    from gcs.__main__ import main

    out = tmp_path / "metric.safetensors"
    argv = ["depth-train", "--loss", "metric", "--init", "models/student/metric.safetensors"]
    argv += ["--frames", "16", "--pilot-frames", "8", "--eval-frames", "6", "--steps", "2", "--batch", "4"]
    argv += ["--render", "160x120", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    report = json.loads((tmp_path / "metric_train_report.json").read_text())
    data = report["data"]
    assert (data["train_frames"], data["random_frames"], data["pilot_frames"]) == (24, 16, 8)
    assert data["init"] == "models/student/metric.safetensors" and data["pilot_seed"] == 5000
    near = report["eval"]["hallway"]["near_read_far"]
    assert set(near) == {"0.1-0.5 m", "0.5-1.0 m", "1.0-2.0 m"}
    card = (tmp_path / "METRIC_MODEL_CARD.md").read_text()
    assert "frames from the pilot's own flights" in card and "Fine-tuned from" in card
    assert "Near pixels read far" in card


def test_depth_train_help_states_the_pilot_defaults_the_code_uses() -> None:
    import argparse

    from gcs.commands import depth_train
    from gcs.depth.onpolicy import PILOT_SEED
    from tests.gcs.help_defaults import help_lines

    lines = help_lines(depth_train.add_arguments)
    parser = argparse.ArgumentParser()
    depth_train.add_arguments(parser)
    args = parser.parse_args([])
    assert (args.pilot_frames, args.pilot_seed, args.init) == (0, PILOT_SEED, None)
    assert "(default: 0)" in lines["--pilot-frames"] and f"(default: {PILOT_SEED}:" in lines["--pilot-seed"]
