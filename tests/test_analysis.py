"""The move clearance of ``analysis.crash_clearance`` (what its crash figures are made of), and
``analysis.reflex_crashes``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis.crash_clearance import clearances
from shared.grid import ActionGrid


def test_a_move_reads_the_depth_in_its_own_direction() -> None:
    grid = ActionGrid()
    wall = np.full((240, 320), 1.0, dtype=np.float32)
    assert np.allclose(clearances(wall, grid, 11.0), 1.0)
    # A post at 0.3 m on the left third of the image, open space (6 m) elsewhere.
    scene = np.full((240, 320), 6.0, dtype=np.float32)
    scene[:, :100] = 0.3
    c = clearances(scene, grid, 11.0)
    left, straight, right = grid.centre * grid.steps, grid.straight_action, grid.centre * grid.steps + 6
    assert np.isclose(c[left], 0.3) and c[straight] == 6.0 and c[right] == 6.0
    # Mirrored scene, mirrored clearances.
    assert np.allclose(clearances(scene[:, ::-1].copy(), grid, 11.0), c[[grid.mirror(a) for a in range(49)]])


@pytest.mark.timeout(180)
def test_reflex_crashes_flies_the_product_reflex_and_classes_its_crashes(tmp_path: Path) -> None:
    """A short real run (one layout, 3 m): the table's classes, and the reflex's flags refused by name."""
    out = tmp_path / "crashes.json"
    cmd = [sys.executable, "-m", "analysis.reflex_crashes", "--runs", "1", "--cap-m", "3", "--json", str(out)]
    done = subprocess.run(
        [*cmd, "--reflex-body-radius-m", "0.2"], capture_output=True, text=True, timeout=170
    )
    assert done.returncode == 0, done.stderr
    assert "| in the window |" in done.stdout and "| out of view |" in done.stdout
    data = json.loads(out.read_text())
    assert len(data["msf_m"]) == 1 and 0 < data["msf_m"][0] <= 3.0 + 1e-6
    assert data["args"]["reflex_body_radius_m"] == 0.2
    bad = subprocess.run([*cmd, "--reflex-guard-m", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--reflex-guard-m 0.0: the guard must be > 0 m" in bad.stderr


@pytest.mark.timeout(240)
def test_reflex_crashes_flies_a_held_out_arena_as_gcs_eval_does(tmp_path: Path) -> None:
    """--arena/--first-run/--start-yaw-offset-deg: hallway run 1 (seed 0 + 1, start pose 1, turned
    round) flies what gcs eval flies."""
    out = tmp_path / "crashes.json"
    tool = [sys.executable, "-m", "analysis.reflex_crashes", "--arena", "hallway", "--seed", "0"]
    tool += ["--start-yaw-offset-deg", "180"]
    done = subprocess.run(
        [*tool, "--first-run", "1", "--runs", "1", "--cap-m", "2", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=200,
    )
    assert done.returncode == 0, done.stderr
    assert "1 hallway runs from seed 1" in done.stdout
    ev = tmp_path / "eval"
    cmd = [sys.executable, "-m", "gcs", "eval", "--arena", "hallway", "--seed", "0", "--runs", "2"]
    cmd += ["--cap-m", "2", "--policy", "models/policy/dppo.pt", "--depth", "student", "--reflex"]
    cmd += ["--depth-engine", "onnxruntime", "--no-plots", "--start-yaw-offset-deg", "180", "--out", str(ev)]
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=200).returncode == 0
    run1 = next(r for r in json.loads((ev / "msf.json").read_text())["runs"] if r["run"] == 1)
    assert run1["safe_flight_m"] > 1.0
    assert json.loads(out.read_text())["msf_m"] == [pytest.approx(run1["safe_flight_m"], abs=1e-9)]


def test_what_a_crash_hit_and_where_it_was_seen() -> None:
    """Straight at the hallway's corner until the crash: the wall hit lay dead ahead at each
    decision, nearer each time, in view, and (here the estimate is the truth) read as it is."""
    import gymnasium as gym

    from analysis.reflex_crashes import what_it_hit
    from shared.grid import STRAIGHT_ACTION
    from shared.sim_env import extras

    env = gym.make("sim:MavNav-v0", arena="hallway", mode="step", max_steps=50)
    try:
        env.reset(seed=0, options={"start_index": 0})  # facing a corner 1.7 m away
        frames: list[tuple[np.ndarray, float, np.ndarray, np.ndarray]] = []
        for _ in range(10):
            v = env.unwrapped.vehicle  # type: ignore[attr-defined]
            truth = extras(env).depth_m().copy()
            frames = [*frames[-2:], (v.pos.copy(), float(v.yaw_deg), truth, truth)]
            _, _, terminated, _, _ = env.step(STRAIGHT_ACTION)
            if terminated:
                break
        assert terminated
        hit = what_it_hit(env, frames)
    finally:
        env.close()
    last = hit["last"]
    assert len(last) == 3 and max(hit["box_m"]) > 1.0  # a wall
    assert [r["ahead_m"] for r in last] == sorted((r["ahead_m"] for r in last), reverse=True)
    assert all(abs(r["bearing_deg"]) < 35 and r["in_view"] for r in last)
    seen = hit["last_seen"]
    assert seen == last[-1] and seen["estimate_m"] == seen["true_m"]
    assert abs(seen["true_m"] - (seen["ahead_m"] - 0.05)) < 0.15  # its z-depth from the camera


@pytest.mark.timeout(240)
def test_student_near_scores_students_on_the_pilots_frames(tmp_path: Path) -> None:
    """A short real run: 6 of the pilot's decisions per appearance, the shipped metric student
    twice (the same file gives the same figures), and a relative student refused by name."""
    out = tmp_path / "near.json"
    cmd = [sys.executable, "-m", "analysis.student_near", "--frames", "6", "--held-out-frames", "0"]
    ok = ["a=models/student/metric.safetensors", "b=models/student/metric.safetensors"]
    done = subprocess.run(
        [*cmd, *ok, "--cache", str(tmp_path), "--json", str(out)], capture_output=True, text=True, timeout=200
    )
    assert done.returncode == 0, done.stderr
    sets = json.loads(out.read_text())["sets"]
    assert set(sets) == {"pilot, randomised", "pilot, default"}
    for by_student in sets.values():
        assert by_student["a"] == by_student["b"]
        for band in by_student["a"].values():
            assert band["pixels"] == 0 or 0.0 <= band["read_far"] + band["read_near"] <= 1.0
    assert sorted(p.name for p in tmp_path.glob("pilot-eval-*.npz")) == [
        "pilot-eval-6-7000-default.npz",
        "pilot-eval-6-7000.npz",
    ]
    assert "| pilot, default (6) | a |" in done.stdout
    bad = subprocess.run(
        [*cmd, "r=models/student/student.safetensors"], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2 and "is a relative student" in bad.stderr


def _msf(folder: Path, flights: list[float], seeds: list[int] | None = None) -> Path:
    folder.mkdir()
    runs = [
        {
            "arena": "meta",
            "density": "medium",
            "run": i,
            "seed": (seeds or list(range(2000, 2000 + len(flights))))[i],
            "start_index": i,
            "safe_flight_m": m,
            "collided": m < 100.0,
        }
        for i, m in enumerate(flights)
    ]
    (folder / "msf.json").write_text(json.dumps({"meta": {}, "summary": [], "runs": runs}))
    return folder


def test_paired_compares_the_same_runs_run_for_run(tmp_path: Path) -> None:
    from analysis.paired import compare, load_runs, main

    cand = load_runs(_msf(tmp_path / "c", [100.0, 40.0, 30.0, 100.0]))
    base = load_runs(_msf(tmp_path / "b", [100.0, 20.0, 50.0, 60.0]))
    r = compare(cand, base)
    # Differences 0, +20, -20, +40: mean +10, sample std 25.82, SE 12.91.
    assert r["runs"] == 4 and (r["longer"], r["shorter"], r["same"]) == (2, 1, 1)
    assert r["difference"][0] == pytest.approx(10.0) and r["difference"][1] == pytest.approx(12.91, abs=0.01)
    assert r["candidate"][0] == pytest.approx(67.5) and r["collisions"] == (2, 3)
    assert main([str(tmp_path / "c"), str(tmp_path / "b")]) == 0
    # Runs from other layouts are not paired: refused, as is a folder with no records.
    _msf(tmp_path / "other", [1.0, 2.0, 3.0, 4.0], seeds=[1, 2, 3, 4])
    assert main([str(tmp_path / "c"), str(tmp_path / "other")]) == 2
    assert main([str(tmp_path / "c"), str(tmp_path)]) == 2
    # An evaluation of two policies: which one must be named.
    two = json.loads((tmp_path / "b" / "msf.json").read_text())
    two["runs"] += [{**r, "policy": "heuristic"} for r in two["runs"]]
    for r in two["runs"][:4]:
        r["policy"] = "dppo"
    (tmp_path / "b" / "msf.json").write_text(json.dumps(two))
    assert main([str(tmp_path / "c"), str(tmp_path / "b")]) == 2
    dppo = load_runs(tmp_path / "b", "dppo")
    assert {k: r["safe_flight_m"] for k, r in dppo.items()} == {
        k: r["safe_flight_m"] for k, r in base.items()
    }


def test_loop_direction_says_which_way_round_a_path_went(tmp_path: Path) -> None:
    from analysis.loop_direction import CENTRE, directions, main

    cx, cy = CENTRE
    # One lap anticlockwise (seen from above) on a 10 m circle round the centre, 0.4 m steps.
    n = round(2 * np.pi * 10 / 0.4)
    lap = [(cx + 10 * np.cos(2 * np.pi * i / n), cy + 10 * np.sin(2 * np.pi * i / n)) for i in range(n + 1)]
    d = directions(lap)
    assert d["net_deg"] == pytest.approx(360.0, abs=1e-6) and d["clockwise_m"] == 0.0
    assert d["anticlockwise_m"] == pytest.approx(2 * np.pi * 10, abs=10.5)  # the last piece may be short
    back = directions(lap[::-1])
    assert back["net_deg"] == pytest.approx(-360.0, abs=1e-6) and back["first_deg"] < 0
    # Set off clockwise for a quarter lap, then turned round: the net says anticlockwise, the
    # first 30 m clockwise, and both ways are counted.
    q = n // 4
    turned = lap[q::-1] + lap[1:]
    t = directions(turned)
    assert t["first_deg"] < 0 < t["net_deg"] and t["clockwise_m"] > 0 and t["anticlockwise_m"] > 0
    folder = tmp_path / "eval"
    folder.mkdir()
    runs = [
        {"arena": "hallway", "density": "medium", "run": i, "path": p}
        for i, p in enumerate([lap, lap[::-1], turned])
    ]
    (folder / "msf.json").write_text(json.dumps({"runs": runs}))
    assert main([str(folder)]) == 0
    assert main([str(tmp_path / "nothing")]) == 2
