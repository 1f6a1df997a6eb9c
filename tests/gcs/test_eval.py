"""``python -m gcs eval``: MSF on the real simulator with a tiny cap; table, JSON and plots written."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gcs.__main__ import main
from gcs.evaluation.report import moving_average, plot_return_curve, read_returns
from gcs.evaluation.runner import EvalSpec, evaluate
from gcs.policy.files import make_contract, save_policy
from gcs.policy.net import DPPONet
from gcs.train.tblog import EPISODE_FIELDS


def test_eval_tiny_cap_writes_table_json_and_plots(tmp_path: Path) -> None:
    pol = save_policy(tmp_path / "net.pt", DPPONet(), make_contract(motion="step"), {"steps": 0})
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with open(run_dir / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=EPISODE_FIELDS)
        w.writeheader()
        for i in range(30):
            w.writerow(
                {k: 0 for k in EPISODE_FIELDS} | {"episode": i + 1, "step": 10 * i, "return_raw": float(i)}
            )
    out = tmp_path / "eval"
    rc = main(
        ["eval", "--policy", str(pol), "--policy", "random", "--policy", "straight", "--policy", "heuristic",
         "--arena", "hallway", "--runs", "2", "--cap-m", "3", "--seed", "5", "--out", str(out),
         "--training-log", str(run_dir), "--window", "10"]
    )  # fmt: skip
    assert rc == 0
    data = json.loads((out / "msf.json").read_text())
    assert set(data["meta"]["code"]) == {"commit", "dirty"}  # which code flew it, to replay a run
    assert {r["policy"] for r in data["summary"]} == {"net", "random", "straight", "heuristic"}
    for row in data["summary"]:
        assert row["runs"] == 2 and 0.0 <= row["mean_m"] <= 3.0 + 1e-9 and row["max_m"] >= row["mean_m"]
    runs = data["runs"]
    # Every policy starts run i from the same seeded pose.
    for i in range(2):
        starts = {tuple(r["path"][0]) for r in runs if r["run"] == i}
        assert len(starts) == 1
    for r in runs:
        assert r["capped"] or r["collided"] or r["steps"] > 0
        # Our MSF account agrees with the env's own (both: horizontal path until collision or cap).
        assert abs(r["safe_flight_m"] - min(r["env_safe_flight_m"], 3.0)) < 1e-6
    table = (out / "msf.md").read_text()
    assert "| hallway | heuristic | sim-truth | step | 2 |" in table
    for name in ("net", "random", "straight", "heuristic"):
        assert (out / f"paths_hallway-medium_{name}.png").stat().st_size > 5000
    assert (out / "return_curve.png").stat().st_size > 5000


def test_jobs_spread_cells_over_processes_with_the_same_records(tmp_path: Path) -> None:
    pol = save_policy(tmp_path / "net.pt", DPPONet(), make_contract(motion="step"), {"steps": 0})
    common = ["--policy", str(pol), "--policy", "heuristic", "--arena", "hallway", "--arena", "testbed:low",
              "--runs", "2", "--cap-m", "4", "--seed", "3", "--no-plots"]  # fmt: skip
    for depth in ("sim-truth", "student"):
        # On the student with the reflex and its memory (as the pilot flies): the same decisions too.
        extra = ["--depth", depth] + (["--frame-size", "160x120", "--reflex"] if depth == "student" else [])
        assert main(["eval", *common, *extra, "--out", str(tmp_path / f"one-{depth}")]) == 0
        assert main(["eval", *common, *extra, "--jobs", "2", "--out", str(tmp_path / f"two-{depth}")]) == 0
        one = json.loads((tmp_path / f"one-{depth}" / "msf.json").read_text())["runs"]
        two = json.loads((tmp_path / f"two-{depth}" / "msf.json").read_text())["runs"]
        assert len(one) == 8
        assert all(bool(r["reflex"]) == (depth == "student") for r in one)  # the reflex decided
        drop = ("wall_s",)
        assert [{k: v for k, v in r.items() if k not in drop} for r in two] == [
            {k: v for k, v in r.items() if k not in drop} for r in one
        ]


class FakeBackend:
    """A depth backend registered like the real ones: RGB in, 'inverse depth' (brightness) out."""

    name = "fake"
    kind = "inverse"
    span_min = 0.05
    diagnosis_only = True

    def __init__(self) -> None:
        self.frames: list[tuple[int, int]] = []

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        self.frames.append(rgb.shape[:2])
        return rgb.mean(axis=2).astype(np.float32) / 255.0


def test_eval_feeds_rendered_rgb_through_the_depth_backend() -> None:
    fake = FakeBackend()
    spec = EvalSpec(
        arenas=[("hallway", "medium")],
        policies=["heuristic"],
        runs=1,
        cap_m=2.0,
        depth="onnx",  # a backend name (the CLI's choices); the fake stands in for it
        frame_size=(160, 120),
    )
    records, maps = evaluate(spec, backend=fake)
    assert fake.frames and set(fake.frames) == {(120, 160)}
    assert records[0].depth == "onnx" and len(fake.frames) == records[0].steps
    assert maps["hallway:medium"] is not None


def test_observer_sees_every_decision_and_the_frame_it_was_made_from() -> None:
    import gymnasium as gym

    from gcs.evaluation.runner import fly, make_actor, sim_truth_view

    _, actor = make_actor("heuristic", None, 0)
    seen: list[tuple[np.ndarray, int, np.ndarray, tuple[float, float]]] = []
    env = gym.make("sim:MavNav-v0", arena="hallway", seed=0, obs="depth", mode="step", max_steps=200)
    try:
        rec = fly(
            env, actor, sim_truth_view, seed=0, start_index=0, cap_m=6.0, max_steps=200,
            label={"arena": "hallway", "density": "medium", "policy": "heuristic", "depth": "sim-truth",
                   "mode": "step", "run": 0},
            observer=lambda v, a, p, info: seen.append((v, a, p, (info["pose"][0], info["pose"][1]))),
        )  # fmt: skip
    finally:
        env.close()
    assert len(seen) == rec.steps > 0
    # Decision k was made on the frame at path point k (the start, then after each move).
    for k, (view, action, probs, xy) in enumerate(seen):
        assert view.shape == (128, 128) and view.dtype == np.uint8
        assert action == int(np.argmax(probs)) and probs.shape == (49,)
        assert np.allclose(xy, rec.path[k], atol=1e-3)


def test_return_curve_reads_csv_and_averages(tmp_path: Path) -> None:
    assert np.allclose(moving_average(np.array([0.0, 2.0, 4.0, 6.0]), 2), [0.0, 1.0, 3.0, 5.0])
    (tmp_path / "episodes.csv").write_text("episode,return_raw\n2,5\n1,3\n")
    assert list(read_returns(tmp_path)) == [3.0, 5.0]
    assert plot_return_curve(tmp_path, tmp_path / "c.png", window=2).is_file()


def test_start_yaw_offset_flies_the_same_start_the_other_way() -> None:
    def first_step(offset: float) -> tuple[np.ndarray, np.ndarray]:
        spec = EvalSpec(arenas=[("hallway", "medium")], policies=["straight"], runs=1, cap_m=0.5)
        spec.start_yaw_offset_deg = offset
        (rec,), _ = evaluate(spec)
        return np.array(rec.path[0]), np.array(rec.path[1]) - np.array(rec.path[0])

    start0, step0 = first_step(0.0)
    start180, step180 = first_step(180.0)
    np.testing.assert_allclose(start0, start180, atol=1e-6)
    # Straight ahead, turned round: the first step goes the opposite way.
    assert float(np.dot(step0, step180)) < -0.9 * float(np.dot(step0, step0))


def _eval_args(argv: list[str]) -> argparse.Namespace:
    from gcs.commands import evaluate as ev

    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    return p.parse_args(argv)


def test_eval_help_states_the_real_defaults() -> None:
    from gcs.commands import evaluate as ev
    from gcs.depth import PREFIX, DepthOptions
    from gcs.device import DeviceOptions
    from gcs.evaluation.spec import EvalSpec
    from gcs.pilot.reflex import PREFIX as REFLEX_PREFIX
    from gcs.pilot.reflex import ReflexConfig
    from tests.gcs.help_defaults import assert_help_states_defaults, help_lines

    assert assert_help_states_defaults(ev.add_arguments, ev.EvalConfig) == 8
    not_flags = ("arenas", "policies", "device")  # from --arena, --policy and --device
    assert assert_help_states_defaults(ev.add_arguments, EvalSpec, skip=not_flags) == 13
    assert assert_help_states_defaults(ev.add_arguments, ReflexConfig, prefix=REFLEX_PREFIX) == 9
    assert assert_help_states_defaults(ev.add_arguments, DepthOptions, prefix=PREFIX) == 4
    assert assert_help_states_defaults(ev.add_arguments, DeviceOptions) == 1
    lines = help_lines(ev.add_arguments)
    cfg = ev.EvalConfig.from_args(_eval_args(["--out", "x"]))
    assert cfg.spec.depth == "sim-truth" and "(default: sim-truth)" in lines["--depth"]
    assert "the shipped policy models/policy/dppo.pt" in lines["--policy"] and ev.DEFAULT_POLICY.is_file()
    assert cfg.spec.policies == [str(ev.DEFAULT_POLICY), "random", "straight", "heuristic"]
    assert cfg.spec.arenas == [("hallway", "medium")] and "Arena (repeatable)" in lines["--arena"]
    assert cfg.spec.jpeg_quality == 85 and "(default: 85)" in lines["--jpeg-quality"]
    assert cfg.spec.device == "cpu" and cfg.device_options.device == "auto"  # resolved in run()


def test_eval_flags_land_in_their_config_fields() -> None:
    from gcs.commands import evaluate as ev

    cfg = ev.EvalConfig.from_args(
        _eval_args(
            ["--policy", "random", "--policy", "p.pt", "--arena", "testbed:low", "--arena", "hallway",
             "--density", "high", "--runs", "3", "--cap-m", "50", "--start-yaw-offset", "180",
             "--frame-size", "160x120", "--jpeg-quality", "0", "--env-kwargs", '{"a": 1}', "--no-plots",
             "--jobs", "2", "--depth", "student", "--depth-engine", "onnxruntime", "--device", "cpu",
             "--training-log", "r1", "--training-log", "r2", "--out", "o"]
        )
    )  # fmt: skip
    spec = cfg.spec
    assert spec.policies == ["random", "p.pt"] and spec.arenas == [("testbed", "low"), ("hallway", "high")]
    assert (spec.runs, spec.cap_m, spec.start_yaw_offset_deg, spec.frame_size) == (3, 50.0, 180.0, (160, 120))
    assert spec.jpeg_quality is None and spec.env_kwargs == {"a": 1} and spec.depth == "student"
    assert (cfg.plots, cfg.jobs, cfg.out, cfg.training_log) == (False, 2, Path("o"), [Path("r1"), Path("r2")])
    assert cfg.depth_options.engine == "onnxruntime" and cfg.device_options.device == "cpu"
    # --device is not the spec's device until run() resolves it.
    assert spec.device == "cpu"
    assert ev.EvalConfig.from_args(_eval_args(["--device", "cuda"])).spec.device == "cpu"


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--cap-m", "-5"], "--cap-m -5.0: the distance cap must be > 0"),
        (["--runs", "0"], "--runs 0: need at least one run"),
        (["--depth", "student", "--depth-model", "/nope"], "/nope"),
        (["--policy", "/nope.pt"], "/nope.pt"),
        (["--jpeg-quality", "101"], "--jpeg-quality 101 is not 0..100"),
    ],
)
def test_eval_refuses_bad_input_in_one_line(
    tmp_path: Path, flags: list[str], says: str, caplog: pytest.LogCaptureFixture
) -> None:
    out = str(tmp_path / "o")
    rc = main(["eval", "--arena", "hallway", "--runs", "1", "--cap-m", "1", *flags, "--out", out])
    assert rc == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and says in errors[0], errors


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--frame-size", "320by240"], "argument --frame-size: expected a size WxH"),
        (["--env-kwargs", "{nope"], "argument --env-kwargs: not JSON"),
        (["--mode", "fast"], "argument --mode: invalid choice: 'fast'"),
    ],
)
def test_eval_refuses_a_malformed_flag_in_one_line(
    tmp_path: Path, flags: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["eval", "--arena", "hallway", *flags, "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert says in err[-1] and err[-1].startswith("python -m gcs eval: error:"), err
    assert not (tmp_path / "o").exists()


def test_step_limit_leaves_the_reflex_room_for_its_turns() -> None:
    # 100 m of 0.4 m steps, +20 % and 10: 310 steps. A turn in place flies nothing, so with the
    # reflex a run gets as many again; an explicit --max-steps is kept as it is.
    assert EvalSpec(cap_m=100.0).steps_limit() == 310
    assert EvalSpec(cap_m=100.0, reflex=True).steps_limit() == 620
    assert EvalSpec(cap_m=100.0, reflex=True, max_steps=50).steps_limit() == 50
