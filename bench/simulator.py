"""Simulator benchmark: env steps/s (one and two processes), render cost, a PyFlyt ratio.

    .venv/bin/python bench/simulator.py                 # everything (creates the PyFlyt venv once)
    .venv/bin/python bench/simulator.py --no-pyflyt     # skip the peer simulator
    .venv/bin/python bench/simulator.py --steps 3000 --arena hallway

What it measures, on this machine, with the load it has right now (printed: the box is shared):
- ``MavNav-v0`` env steps per second at the policy view (128x96 render -> 128x128 uint8 view,
  reward on metric depth), ``step`` mode, random actions, auto-reset on collision, in one
  process and in two processes running side by side (spawned, so each has its own pybullet);
- the cost of one step's parts: render at 128x96, view, reward, swept collision;
- TinyRenderer milliseconds per frame at 128x96, 320x240 and 960x720;
- PyFlyt (PyPI ``PyFlyt``, the bench extra) flying a QuadX with its camera at the same 128x96,
  one camera frame per env step (30 fps camera, its default 240 Hz physics / 120 Hz control), in a
  scene with as many boxes as ours. PyFlyt pins numpy < 2, which this project's environment does
  not allow, so it runs in its own venv (default ``~/.cache/mavnav/venv-pyflyt``, made here with
  ``python -m venv`` + ``pip install PyFlyt``); if that fails the table says so.
Targets: >= 150 env steps/s per process and >= 1.8x with two processes.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]

DEFAULT_PYFLYT_VENV = Path(os.environ.get("MAVNAV_CACHE", Path.home() / ".cache" / "mavnav")) / "venv-pyflyt"


def env_rate(arena: str, steps: int, seed: int, start: Any = None, out: Any = None) -> tuple[float, float]:
    """Env steps per wall-clock second and per CPU second of this process (random actions,
    auto-reset). The CPU figure is what the process would do with a core to itself."""
    import gymnasium as gym
    import numpy as np

    import sim  # noqa: F401 - registers MavNav-v0

    env = gym.make("sim:MavNav-v0", arena=arena, seed=seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(50):  # warm-up: caches, first allocations
        if any(env.step(int(rng.integers(49)))[2:4]):
            env.reset()
    if start is not None:
        start.wait()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(49)))
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)
    env.close()
    if out is not None:
        out.put(rate)
    return rate


def parallel_rates(arena: str, steps: int, n: int) -> list[tuple[float, float]]:
    ctx = mp.get_context("spawn")
    start = ctx.Barrier(n)
    out = ctx.Queue()
    procs = [ctx.Process(target=env_rate, args=(arena, steps, 100 + i, start, out)) for i in range(n)]
    for p in procs:
        p.start()
    rates = [out.get(timeout=600) for _ in procs]
    for p in procs:
        p.join(30)
    return rates


def breakdown(arena: str, n: int = 200) -> dict[str, float]:
    """Milliseconds (sweep: microseconds) for each part of one env step."""
    import numpy as np

    from shared.reward import reward_metric
    from shared.view import METRIC_SPAN_MIN, depth_to_view, view_to_uint8
    from sim.arenas import StartSampler, build_arena
    from sim.world import World

    spec = build_arena(arena, seed=0)
    w = World(spec)
    w.set_inflation(0.12, 0.12, 0.07)
    pose = StartSampler(spec).fixed(0)
    pos = (pose.x, pose.y, pose.z)
    res: dict[str, float] = {}

    def timed(fn: Any, k: int) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(k):
            fn()
        return (time.perf_counter() - t0) / k

    _, depth = w.render_rgbd(pos, pose.yaw_deg, 128, 96, need_rgb=False)
    depth = depth.copy()
    res["render 128x96 (depth only) ms"] = 1e3 * timed(
        lambda: w.render_rgbd(pos, pose.yaw_deg, 128, 96, need_rgb=False), n
    )
    res["view (depth_to_view + uint8) ms"] = 1e3 * timed(
        lambda: view_to_uint8(depth_to_view(depth, "metric", METRIC_SPAN_MIN)), n
    )
    res["reward_metric ms"] = 1e3 * timed(lambda: reward_metric(depth, False), n)
    a = np.array(pos)
    b = a + np.array([0.4, 0.0, 0.05])
    res[f"swept collision ({len(spec.boxes)} boxes) us"] = 1e6 * timed(lambda: w.sweep(a, b), n * 10)
    for size, k in (((128, 96), n), ((320, 240), max(10, n // 10)), ((960, 720), 5)):
        res[f"render {size[0]}x{size[1]} RGB+depth ms"] = 1e3 * timed(
            lambda s=size: w.render_rgbd(pos, pose.yaw_deg, s[0], s[1]), k
        )
    w.close()
    return res


PYFLYT_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    from PyFlyt.core import Aviary
    steps, boxes = int(sys.argv[1]), int(sys.argv[2])
    opts = dict(use_camera=True, camera_resolution=(96, 128), camera_fps=30,
                camera_FOV_degrees=70, camera_angle_degrees=0)
    env = Aviary(start_pos=np.array([[0.0, 0.0, 1.0]]), start_orn=np.zeros((1, 3)), drone_type="quadx",
                 render=False, drone_options=opts, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(boxes):
        he = rng.uniform(0.2, 1.0, 3).tolist()
        col = env.createCollisionShape(env.GEOM_BOX, halfExtents=he)
        vis = env.createVisualShape(env.GEOM_BOX, halfExtents=he, rgbaColor=[*rng.uniform(0, 1, 3), 1])
        # A ring of boxes 3-15 m out, so the camera sees clutter while the drone turns on the spot
        # (a drone flying into a box makes PyFlyt's contact bookkeeping fail).
        r, a = rng.uniform(3.0, 15.0), rng.uniform(0, 2 * np.pi)
        env.createMultiBody(0, col, vis, basePosition=[r * np.cos(a), r * np.sin(a), 1.0])
    env.set_mode(6)
    env.set_setpoint(0, np.array([0.0, 0.0, 0.5, 0.0]))  # vx, vy, yaw rate (rad/s), vz
    per_frame = 4  # 120 Hz control steps per 30 fps camera frame
    for _ in range(20):
        env.step()
    t0 = time.perf_counter()
    frames = 0
    for i in range(steps):
        for _ in range(per_frame):
            env.step()
        img = env.drones[0].rgbaImg
        frames += 1
    dt = time.perf_counter() - t0
    print(json.dumps({"steps_s": frames / dt, "shape": list(np.asarray(img).shape)}))
    """
)


def pyflyt_rate(venv: Path, steps: int, boxes: int) -> tuple[float | None, str]:
    py = venv / "bin" / "python"
    if not py.exists():
        try:
            subprocess.run(
                [sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300
            )
            r = subprocess.run(
                [str(py), "-m", "pip", "install", "-q", "PyFlyt"], capture_output=True, text=True, timeout=900
            )
            if r.returncode != 0:
                return None, "pip install PyFlyt failed: " + (r.stderr.strip().splitlines() or ["?"])[-1]
        except (subprocess.SubprocessError, OSError) as e:
            return None, f"could not create the PyFlyt venv at {venv}: {e}"
    r = subprocess.run(
        [str(py), "-c", PYFLYT_SCRIPT, str(steps), str(boxes)],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    if r.returncode != 0:
        return None, "PyFlyt run failed: " + (r.stderr.strip().splitlines() or ["?"])[-1]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1]
    d = json.loads(line)
    version = subprocess.run(
        [str(py), "-c", "import importlib.metadata as m; print(m.version('PyFlyt'))"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    return float(
        d["steps_s"]
    ), f"PyFlyt {version}, QuadX camera {d['shape'][1]}x{d['shape'][0]}, {boxes} boxes"


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--arena", default="meta", help="arena for the env rate (default meta, the training one)")
    ap.add_argument("--steps", type=int, default=2000, help="env steps per measurement")
    ap.add_argument("--no-pyflyt", action="store_true", help="skip the PyFlyt comparison")
    ap.add_argument("--pyflyt-venv", type=Path, default=DEFAULT_PYFLYT_VENV, help="venv for PyFlyt")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON here")
    args = ap.parse_args()

    from gcs.provenance import short_commit

    rows: list[tuple[str, str]] = []
    load0 = os.getloadavg()
    rows.append(
        (
            "machine",
            f"{platform.machine()}, {os.cpu_count()} cores, load {load0[0]:.2f} at start",
        )
    )
    rows.append(("commit", short_commit()))

    for part, ms in breakdown(args.arena).items():
        rows.append((part, f"{ms:.3f}" if "us" not in part else f"{ms:.1f}"))

    one, one_cpu = parallel_rates(args.arena, args.steps, 1)[0]
    both = parallel_rates(args.arena, args.steps, 2)
    two = [r for r, _ in both]
    rows.append((f"env steps/s, 1 process ({args.arena}, step mode)", f"{one:.0f}   (target >= 150)"))
    rows.append(("  the same per CPU-second (load-independent)", f"{one_cpu:.0f}"))
    rows.append(("env steps/s, 2 processes side by side", f"{two[0]:.0f} + {two[1]:.0f} = {sum(two):.0f}"))
    rows.append(("speed-up with 2 processes", f"{sum(two) / one:.2f}x   (target >= 1.8x)"))
    # Per CPU-second each: if the two do not slow each other down (cache, memory bandwidth), two
    # free cores give 2x; a lower wall-clock speed-up then only means the cores were not free.
    cpu2 = [c for _, c in both]
    rows.append(
        (
            "  2 processes per CPU-second each",
            f"{cpu2[0]:.0f}, {cpu2[1]:.0f}  (= {sum(cpu2) / (2 * one_cpu):.2f} of the single one's)",
        )
    )
    hall, hall_cpu = parallel_rates("hallway", max(500, args.steps // 2), 1)[0]
    rows.append(("env steps/s, 1 process (hallway)", f"{hall:.0f}   ({hall_cpu:.0f} per CPU-second)"))

    pyflyt: float | None = None
    if not args.no_pyflyt:
        pyflyt, note = pyflyt_rate(args.pyflyt_venv, max(200, args.steps // 4), 45)
        if pyflyt is None:
            rows.append(("PyFlyt", f"NOT MEASURED: {note}"))
        else:
            rows.append(("PyFlyt camera env steps/s (1 frame per step)", f"{pyflyt:.0f}   ({note})"))
            rows.append(("MavNav / PyFlyt (wall-clock rates)", f"{one / pyflyt:.1f}x"))
    load1 = os.getloadavg()
    rows.append(
        ("load average at end", f"{load1[0]:.2f} (other processes share these {os.cpu_count()} cores)")
    )

    width = max(len(k) for k, _ in rows)
    print(f"\n{'measure':<{width}}  value")
    print("-" * (width + 40))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    if args.json:
        args.json.write_text(json.dumps(dict(rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
