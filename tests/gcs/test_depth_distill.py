"""Distillation end to end: a tiny Depth Anything teacher, a tiny recording, the real command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gcs.depth import make_backend
from gcs.recording import Recorder
from shared.camera import encode_jpeg
from shared.keys import Keyspace


def _scene(rng: np.random.Generator) -> np.ndarray:
    """A floor-to-ceiling brightness ramp with a few coloured boxes (120x160)."""
    img = np.zeros((120, 160, 3), np.uint8)
    img[:] = np.linspace(40, 200, 120)[:, None, None].astype(np.uint8)
    for _ in range(4):
        x0, y0 = int(rng.integers(0, 140)), int(rng.integers(0, 100))
        img[y0 : y0 + int(rng.integers(10, 40)), x0 : x0 + int(rng.integers(10, 50))] = rng.integers(
            0, 256, 3
        )
    return img


@pytest.fixture(scope="module")
def tiny_teacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from gcs.depth.anything import random_model
    from gcs.depth.da_keys import tiny_config_dict

    model = random_model(tiny_config_dict(), seed=1)
    # A random head sits behind a ReLU and outputs ~0 everywhere: lift it so the targets vary.
    with torch.no_grad():
        model.head.conv3.bias.fill_(1.0)
        model.head.conv3.weight.mul_(1e6)
    d = tmp_path_factory.mktemp("teacher") / "tiny"
    model.save_pretrained(str(d))
    return d


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    keys = Keyspace()
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("rec") / "flight.mcap"
    with Recorder(path, {"keyspace": json.dumps({"base": keys.base})}) as rec:
        for i in range(30):
            rec.add(keys.camera(), encode_jpeg(_scene(rng)), "image/jpeg", json.dumps({"seq": i}).encode())
            rec.add(keys.state(), b'{"v": 1}', "application/json")
        rec.add(keys.camera(), b"not a jpeg", "image/jpeg")
    return path


def test_distillation_lowers_the_loss(tiny_teacher: Path, tiny_recording: Path, tmp_path: Path) -> None:
    from gcs.__main__ import main

    out = tmp_path / "distilled.safetensors"
    report = tmp_path / "report.json"
    argv = [
        "depth-distill",
        str(tiny_recording),
        "--teacher",
        "depth-anything",
        "--depth-model",
        str(tiny_teacher),
        "--depth-size",
        "70",
        "--init",
        "scratch",
        "--steps",
        "60",
        "--batch",
        "8",
        "--lr",
        "3e-3",
        "--threads",
        "1",
        "--out",
        str(out),
        "--report",
        str(report),
        "--no-progress",
    ]
    assert main(argv) == 0
    r = json.loads(report.read_text())
    assert r["frames"] == 30 and r["teacher"] == "depth-anything"
    assert r["train_loss_after"] < 0.8 * r["train_loss_before"], r
    assert r["val_loss_after"] < r["val_loss_before"], r
    student = make_backend("student", out)
    assert student.span_min > 0
    raw = student.estimate(_scene(np.random.default_rng(5)))
    assert raw.shape == (48, 64) and np.isfinite(raw).all()


def test_distill_errors(tiny_recording: Path, tmp_path: Path) -> None:
    from gcs.__main__ import main

    assert main(["depth-distill", str(tmp_path / "none.mcap"), "--no-progress"]) == 2
    # No teacher weights: fails at start with the path problem, before reading any frame.
    assert (
        main(["depth-distill", str(tiny_recording), "--depth-model", str(tmp_path / "nope"), "--no-progress"])
        == 2
    )
