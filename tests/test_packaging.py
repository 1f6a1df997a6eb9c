"""Packaging: what ``pip install .`` ships, and that the installed copy flies from anywhere.

The fast tests check ``pyproject.toml`` against the source tree (every folder with Python code is
a listed package; the shipped model files exist) and where ``gcs.assets`` looks without an
installed ``mavnav_models`` (``python -S``: no site, so no editable install either).

The slow test builds the wheel from a copy of the sources (so that no ``build/`` or egg-info lands
in the checkout, and two runs never share one), offline: ``--no-build-isolation --no-index`` with
this environment's setuptools. It installs the wheel with ``--target`` into a folder outside the
checkout and, from a third folder, runs the installed console scripts ``mavnav-sim`` and
``mavnav-gcs fly`` with their defaults: the shipped policy on the shipped student depth.
``PYTHONPATH`` puts that folder before this environment's own (editable) install, and a probe
checks first that the code and the model files really come from it.
"""

from __future__ import annotations

import configparser
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import Procs, free_port

REPO = Path(__file__).resolve().parents[1]
CODE = ("shared", "edge", "gcs", "sim")
#: What the build reads: pyproject.toml names README.md; the packages; models/ in full, so that
#: the test sees the training runs and logs stay out of the wheel.
SOURCES = ("pyproject.toml", "README.md", *CODE, "models")
#: The only files of the wheel that are not Python code or its metadata.
SHIPPED = {
    "mavnav_models/policy/dppo.pt",
    "mavnav_models/policy/MODEL_CARD.md",
    "mavnav_models/student/student.safetensors",
    "mavnav_models/student/error_model.json",
    "mavnav_models/student/MODEL_CARD.md",
    # The metric student: what a version-2 policy flies on by default.
    "mavnav_models/student/metric.safetensors",
    "mavnav_models/student/METRIC_MODEL_CARD.md",
    # The operator console's page: shipped so it works offline and from an installed wheel.
    "gcs/console/static/index.html",
    "gcs/console/static/console.js",
    "gcs/console/static/console.css",
}
SCRIPTS = {
    "mavnav-edge": "edge.__main__:main",
    "mavnav-gcs": "gcs.__main__:main",
    "mavnav-sim": "sim.__main__:main",
}
#: The flying files are about 6 MB; a wheel much larger has picked up training runs or logs.
MAX_WHEEL_BYTES = 10 * 1024 * 1024
PROBE = """
import json, edge, gcs, shared, sim
from gcs import assets
from gcs.commands import fly
print(json.dumps({
    "edge": edge.__file__, "gcs": gcs.__file__, "shared": shared.__file__, "sim": sim.__file__,
    "policy": str(fly.DEFAULT_POLICY), "student": str(assets.shipped_student()),
    "metric_student": str(assets.shipped_metric_student()), "error_model": str(assets.shipped_error_model()),
}))
"""
#: Where gcs.assets looks, printed by a child (run with -S: no site-packages, no editable install).
WHERE_ASSETS = "from gcs import assets; print(assets.shipped_policy(), assets.shipped_student())"


def _setuptools_config() -> dict[str, Any]:
    with (REPO / "pyproject.toml").open("rb") as f:
        return dict(tomllib.load(f)["tool"]["setuptools"])


def _run(cmd: list[str], timeout_s: float, **kw: Any) -> subprocess.CompletedProcess[str]:
    """``cmd`` to its end; a failure or a run past ``timeout_s`` fails the test with its output."""
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, **kw)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"{cmd!r} still running after {timeout_s:g} s:\n{e.stdout!r}\n{e.stderr!r}")
    assert r.returncode == 0, f"{cmd!r} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    return r


def _bare_env(**extra: str) -> dict[str, str]:
    # Nothing from the caller's environment may point the children at other code or models.
    drop = ("PYTHONPATH", "PYTHONHOME", "MAVNAV_STUDENT_MODEL", "MAVNAV_DEPTH_MODEL", "MAVNAV_DEPTH_ONNX")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    return {**env, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PYTHONNOUSERSITE": "1", **extra}


def test_every_code_folder_is_a_listed_package() -> None:
    cfg = _setuptools_config()
    listed = set(cfg["packages"])
    folders = {
        ".".join(py.parent.relative_to(REPO).parts)
        for top in CODE
        for py in (REPO / top).rglob("*.py")
        if "__pycache__" not in py.parts
    }
    missing = sorted(folders - listed)
    assert not missing, f"add {missing} to [tool.setuptools] packages in pyproject.toml, or they do not ship"
    assert listed - folders == {"mavnav_models"}, sorted(listed - folders)
    assert cfg["package-dir"] == {"mavnav_models": "models"}
    files = cfg["package-data"]["mavnav_models"]
    assert {f"mavnav_models/{f}" for f in files} == {f for f in SHIPPED if f.startswith("mavnav_models/")}
    assert all((REPO / "models" / f).is_file() for f in files), files


def test_without_an_installed_mavnav_models_the_checkout_models_are_used() -> None:
    # -S: no site-packages, hence no editable install; gcs.assets needs only the standard library.
    r = _run([sys.executable, "-S", "-c", WHERE_ASSETS], 60, cwd=REPO, env=_bare_env())
    assert r.stdout.split() == [
        str(REPO / "models" / "policy" / "dppo.pt"),
        str(REPO / "models" / "student" / "student.safetensors"),
    ]


def test_an_installed_mavnav_models_wins_and_a_missing_folder_is_named_inside_it(tmp_path: Path) -> None:
    (tmp_path / "mavnav_models" / "policy").mkdir(parents=True)
    (tmp_path / "mavnav_models" / "policy" / "dppo.pt").write_bytes(b"")
    env = _bare_env(PYTHONPATH=str(tmp_path))
    r = _run([sys.executable, "-S", "-c", WHERE_ASSETS], 60, cwd=REPO, env=env)
    assert r.stdout.split() == [
        str(tmp_path / "mavnav_models" / "policy" / "dppo.pt"),
        str(tmp_path / "mavnav_models" / "student" / "student.safetensors"),
    ]


@pytest.mark.slow
def test_the_wheel_installs_and_flies_from_outside_the_checkout(tmp_path: Path, procs: Procs) -> None:
    src, dist, site, elsewhere, out = (tmp_path / d for d in ("src", "dist", "site", "elsewhere", "out"))
    src.mkdir()
    elsewhere.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(REPO / name, src / name)
    env = _bare_env()
    pip = [sys.executable, "-m", "pip"]
    offline = ["--no-deps", "--no-index", "-q"]
    _run([*pip, "wheel", *offline, "--no-build-isolation", "-w", str(dist), str(src)], 300, env=env)
    (wheel,) = dist.glob("mavnav-*.whl")

    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        (ep_name,) = (n for n in names if n.endswith(".dist-info/entry_points.txt"))
        entry_points = configparser.ConfigParser()
        entry_points.read_string(z.read(ep_name).decode())
    data = {n for n in names if not n.endswith(".py") and ".dist-info/" not in n}
    assert data == SHIPPED, f"the wheel's files besides code: {sorted(data)}"
    assert {n.split("/")[0] for n in names if n.endswith(".py")} == {*CODE}
    assert wheel.stat().st_size < MAX_WHEEL_BYTES, f"{wheel.name}: {wheel.stat().st_size} bytes"
    assert dict(entry_points["console_scripts"]) == SCRIPTS

    _run([*pip, "install", *offline, "--no-compile", "--target", str(site), str(wheel)], 300, env=env)
    scripts = {p.name for p in (site / "bin").iterdir()}
    assert scripts >= set(SCRIPTS), scripts

    # The installed copy, not the checkout nor this environment's editable install.
    env = _bare_env(PYTHONPATH=str(site), MAVNAV_LOG="INFO")
    where = json.loads(_run([sys.executable, "-c", PROBE], 120, cwd=elsewhere, env=env).stdout)
    outside = {k: v for k, v in where.items() if not Path(v).resolve().is_relative_to(site.resolve())}
    assert not outside, f"not from the installed copy in {site}: {outside}"
    assert all(Path(where[k]).is_file() for k in ("policy", "student", "metric_student", "error_model")), (
        where
    )

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zflags = ["--no-multicast"]
    sim = procs.start(
        str(site / "bin" / "mavnav-sim"), *zflags, "--listen", endpoint, env=env, cwd=elsewhere, name="sim"
    )
    pilot = procs.start(
        str(site / "bin" / "mavnav-gcs"), "fly", "--takeoff", "--duration", "3", "--vehicle-wait", "120",
        *zflags, "--connect", endpoint, "--out", str(out), env=env, cwd=elsewhere, name="pilot",
    )  # fmt: skip
    # Generous on a busy machine (torch and pybullet start, warm-up, take-off, 3 s, landing); a
    # simulator that dies ends the wait at once instead of the pilot's vehicle wait.
    deadline = time.monotonic() + 300
    while pilot.poll() is None and sim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    if pilot.poll() is None and sim.poll() is not None:
        pytest.fail(f"the simulator exited {sim.returncode}:\n{Procs.output(sim)[-4000:]}")
    rc = Procs.wait_exit(pilot, 1)  # still running: its stacks into the log, and the test fails
    log = Procs.output(pilot)
    assert rc == 0, log[-4000:]
    assert f"policy {Path(where['policy']).resolve()} loaded" in log, log[-4000:]
    # gcs fly flies its reflex by default, which reads metres: the shipped metric student.
    assert f"student depth {where['metric_student']} loaded" in log, log[-4000:]
    summary = json.loads((out / "flight_summary.json").read_text())
    assert summary["depth"] == "student" and summary["policy"] == "dppo.pt", summary
    assert summary["took_off"] and summary["landed"] and summary["decisions"] >= 1, summary
