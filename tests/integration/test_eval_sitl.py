"""``gcs eval-sitl``: a short real run through ``sim --tello`` -> ``edge`` -> ``gcs fly``.

Distance comes from the emulator's ``sim/truth`` key; the in-process comparison flies the same
start pose. Real processes, real UDP, real H.264, the shipped policy, flown with the pilot's reflex
on the shipped metric student depth network.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from shared.messages import MessageError, Truth, decode, encode
from tests.conftest import REPO


def test_truth_message_round_trips_and_refuses_a_bad_pose() -> None:
    t = Truth(seq=3, stamp_ns=5, pose_m=[1.0, 2.0, 0.9], yaw_deg=-30.0, flying=True, collisions=2)
    assert decode(encode(t), Truth) == t
    with pytest.raises(MessageError):
        decode(b'{"v":1,"pose_m":[1,2],"yaw_deg":0,"flying":true,"collisions":0}', Truth)


def test_eval_sitl_flies_the_chain_and_measures_from_the_simulators_truth(tmp_path: Path) -> None:
    out = tmp_path / "sitl"
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "eval-sitl", "--runs", "1", "--cap-m", "1.5", "--compare",
         "--no-plots", "--out", str(out)],  # the reflex: on by default
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"},
    )  # fmt: skip
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    data = json.loads((out / "msf.json").read_text())
    (run,) = data["runs"]
    assert run["mode"] == "sitl-step" and run["arena"] == "hallway" and run["start_index"] == 0
    (ended,) = data["meta"]["ended"]
    # It took off and flew: the run ends at the cap or a collision, never on a start-up failure.
    assert ended["ended"] in ("cap", "collision"), ended
    assert 0.0 < run["safe_flight_m"] <= 1.5 + 1e-9
    assert run["steps"] >= 1  # the pilot's decisions reached the evaluator
    assert len(run["path"]) >= 2
    logs = out / "logs" / "hallway-medium-0"
    for name in ("emulator", "edge", "pilot"):
        assert (logs / f"{name}.log").stat().st_size > 0
    pilot_log = (logs / "pilot.log").read_text()
    assert "Traceback" not in pilot_log
    # The pilot flew with its reflex, on the metric student, and so did the in-process comparison.
    from gcs.pilot.reflex import ReflexConfig

    shipped = ReflexConfig()
    assert f"reflex on: {shipped}" in pilot_log and "metric" in pilot_log
    assert data["meta"]["reflex"] == dataclasses.asdict(shipped)
    compare = (out / "compare.md").read_text()
    assert "| sitl-step |" in compare and "| step |" in compare
    inproc = json.loads((out / "compare.json").read_text())["in_process"]
    assert inproc[0]["start_index"] == 0 and inproc[0]["depth"] == "student"
    assert sum(inproc[0]["reflex"].values()) == inproc[0]["steps"] >= 1
