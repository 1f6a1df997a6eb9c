"""Where does the pilot with its reflex still crash, and could a per-frame rule have seen it?

    .venv/bin/python -m analysis.reflex_crashes [--runs 40] [--seed 2000] [--reflex-guard-m 1.0 ...]
        [--json docs/results/reflex2/crashes-shipped.json]
    .venv/bin/python -m analysis.reflex_crashes --arena hallway --seed 0 --first-run 10 --runs 10 --cap-m 500

Flies the shipped policy with the pilot's reflex (``gcs.pilot.reflex``, its ``--reflex-*`` flags)
on the shipped metric student, through ``meta`` layouts with corridors (``--seed`` onwards: the
tuning layouts, not the validation seeds 1040-1119 selection rules use), step mode, 100 m cap,
exactly as ``gcs eval --reflex`` does (the same runner; the pilot path: 320x240 render -> camera
JPEG q85 -> the student). ``--arena`` flies another arena instead, with ``gcs eval``'s seeds
(run ``i`` is seed ``--seed + i`` from start pose ``i``; ``--first-run`` starts at run ``i``), to
look at held-out crashes, never to choose a setting by them. At every decision it also reads the
simulator's true depth of the same frame. Each crash is put in one class by the flown move's
*true* clearance at the last decision:

- ``in the window``: under the guard in the move's +-``window`` image window: the obstacle was in
  front, and the estimate read it farther than it was (or every move was blocked: ``forced``);
- ``beside the path``: clear in the window, but the body's swept corridor (every point within
  ``--corridor-m`` of the move's line) meets something nearer than the guard: an obstacle in
  view, near and to the side, narrower than the window there;
- ``out of view``: clear in both: what the body hit had left the view (no per-frame rule sees it).

For each crash it also says what the body hit (the nearest obstacle at the contact, its size)
and where that was at each of the last three decisions: ahead, right and up of the body, its
bearing, and, where it was in view, the estimate and the truth at its pixel. A memory of the
estimate can only block what the estimate once read near.

It also prints how the estimate reads near obstacles: at decisions whose flown move's true window
clearance is in each band, the median of the estimated clearance.
"""

from __future__ import annotations

import argparse
import collections
import functools
import itertools
import json
import math
import sys
import time
from typing import Any

import numpy as np

BANDS_M = (0.0, 0.25, 0.5, 1.0, 2.0, math.inf)
CLASSES = ("in the window", "beside the path", "out of view")


def main() -> None:
    from gcs.pilot.reflex import ReflexConfig, add_reflex_args

    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--policy", default="models/policy/dppo.pt", help="(default: models/policy/dppo.pt)")
    ap.add_argument(
        "--depth-model",
        default="models/student/metric.safetensors",
        help="a metric student (default: models/student/metric.safetensors)",
    )
    ap.add_argument(
        "--arena",
        choices=("meta", "hallway", "testbed", "warehouse"),
        default="meta",
        help="meta: layouts with corridors, a new one each run; else a held-out arena (testbed: medium) "
        "(default: meta)",
    )
    ap.add_argument(
        "--meta-kwargs",
        type=json.loads,
        default={"corridor_p": 0.4},
        metavar="JSON",
        help="the meta generator's settings (default: {\"corridor_p\": 0.4}; loops like the hallway's: "
        '{"loop_p": 1.0})',
    )
    ap.add_argument("--runs", type=int, default=40, help="layouts, one run each (default: 40)")
    ap.add_argument("--first-run", type=int, default=0, help="the first run (default: 0)")
    ap.add_argument(
        "--start-yaw-offset-deg",
        type=float,
        default=0.0,
        metavar="DEG",
        help="turn every start pose by this much, as gcs eval's flag (180: the other way round a loop) "
        "(default: 0)",
    )
    ap.add_argument("--seed", type=int, default=2000, help="first layout seed (default: 2000)")
    ap.add_argument("--cap-m", type=float, default=100.0, help="(default: 100)")
    ap.add_argument(
        "--corridor-m",
        type=float,
        default=0.2,
        help="radius of the true corridor that classes a crash 'beside the path' (default: 0.2)",
    )
    ap.add_argument("--json", help="also write the per-crash records here")
    add_reflex_args(ap)
    args = ap.parse_args()
    try:
        cfg = ReflexConfig.from_args(args)
    except ValueError as e:
        ap.error(str(e))

    import gymnasium as gym
    import torch

    from gcs.depth import DepthOptions
    from gcs.evaluation.runner import EvalSpec, _last_estimate, backend_view, fly
    from gcs.pilot.reflex import KeepLast, Reflex, Reflexed, needs_metric
    from gcs.policy.files import load_policy
    from shared.grid import ActionGrid
    from shared.sim_env import extras

    torch.set_num_threads(1)
    grid = ActionGrid()  # the env's, which the shipped policy's contract holds
    pol = load_policy(args.policy)
    # gcs eval's step limit (room for the reflex's turns), and its env for the arena.
    max_steps = EvalSpec(cap_m=args.cap_m, reflex=True).steps_limit()
    env = gym.make(
        "sim:MavNav-v0",
        arena=args.arena,
        density="medium",
        mode="step",
        max_steps=max_steps,
        view_version=pol.view.version,
        # meta draws a new layout from each run's seed; a held-out arena is made with gcs eval's seed.
        **({"meta": args.meta_kwargs} if args.arena == "meta" else {"seed": args.seed}),
    )
    backend = DepthOptions(model=args.depth_model, engine="onnxruntime").build("student", "cpu", metric=True)
    needs_metric(backend, f"--depth-model {args.depth_model}")
    keep = KeepLast(backend)
    view_fn = backend_view(keep, (320, 240), 85, pol.view)
    window = Reflex(ReflexConfig(window_deg=cfg.window_deg, percentile=cfg.percentile), grid)
    corridor = Reflex(
        ReflexConfig(window_deg=cfg.window_deg, percentile=cfg.percentile, body_radius_m=args.corridor_m),
        grid,
    )
    decisions: list[dict[str, Any]] = []
    # The last decisions' pose and depth images (estimate, truth), for what a crash hit.
    frames: collections.deque[tuple[np.ndarray, float, np.ndarray, np.ndarray]] = collections.deque(maxlen=3)

    class Watched(Reflex):
        """The product reflex, and what the simulator's depth says of each of its decisions."""

        def __call__(self, action: int, probs: np.ndarray, depth_m: np.ndarray) -> Reflexed:
            r = super().__call__(action, probs, depth_m)
            truth = extras(env).depth_m()
            v = env.unwrapped.vehicle  # type: ignore[attr-defined]  # the simulator's own, for the analysis
            frames.append((v.pos.copy(), float(v.yaw_deg), np.array(depth_m, np.float32), truth.copy()))
            decisions.append(
                {
                    "kind": r.kind,
                    "action": r.action,
                    "estimate_m": round(r.clearance_m, 3),
                    "true_window_m": round(float(window.clearances(truth)[r.action]), 3),
                    "true_corridor_m": round(float(corridor.clearances(truth)[r.action]), 3),
                }
            )
            return r

    reflex = Watched(cfg, grid)
    label = {"arena": args.arena, "density": "medium", "policy": "dppo", "depth": "student", "mode": "step"}
    crashes: list[dict[str, Any]] = []
    flown: list[dict[str, Any]] = []
    msf = []
    t0 = time.monotonic()
    for i in range(args.first_run, args.first_run + args.runs):
        decisions.clear()
        frames.clear()
        rec = fly(
            env,
            pol,
            view_fn,
            seed=args.seed + i,
            start_index=i,
            start_yaw_offset_deg=args.start_yaw_offset_deg,
            cap_m=args.cap_m,
            max_steps=max_steps,
            label={**label, "run": i},
            reflex=reflex,
            depth_of=functools.partial(_last_estimate, keep),
        )
        msf.append(rec.safe_flight_m)
        flown += [d for d in decisions if d["kind"] != "turn"]
        if rec.collided and decisions:
            last = decisions[-1]
            if last["true_window_m"] < cfg.guard_m:
                why = CLASSES[0]
            elif last["true_corridor_m"] < cfg.guard_m:
                why = CLASSES[1]
            else:
                why = CLASSES[2]
            after_turn = len(decisions) > 1 and decisions[-2]["kind"] == "turn"
            crashes.append(
                {
                    "seed": args.seed + i,
                    "msf_m": round(rec.safe_flight_m, 2),
                    "class": why,
                    "after_turn": after_turn,
                    "last": decisions[-3:],
                    "hit": what_it_hit(env, frames),
                }
            )
        done = i + 1 - args.first_run
        eta = (time.monotonic() - t0) / done * (args.runs - done)
        print(
            f"run {done}/{args.runs} seed {args.seed + i}: {rec.safe_flight_m:.1f} m"
            f"{' (collision)' if rec.collided else ''}; about {eta / 60:.1f} min to go",
            file=sys.stderr,
        )

    m = np.asarray(msf)
    print(
        f"\n{args.policy}, reflex {cfg}, metric student {args.depth_model}, {args.runs} {args.arena} "
        f"runs from seed {args.seed + args.first_run}, {args.cap_m:g} m cap ({time.monotonic() - t0:.0f} s): "
        f"MSF {m.mean():.1f} ± "
        f"{m.std(ddof=1) / math.sqrt(len(m)) if len(m) > 1 else 0.0:.1f} m, {len(crashes)} crashes\n"
    )
    print("| crash class (the flown move's true clearance, last decision) | crashes | right after a turn |")
    print("|---|---|---|")
    for c in CLASSES:
        these = [x for x in crashes if x["class"] == c]
        print(f"| {c} | {len(these)} | {sum(x['after_turn'] for x in these)} |")
    print("\n| flown move's true window clearance | decisions | median estimated clearance |")
    print("|---|---|---|")
    for lo, hi in itertools.pairwise(BANDS_M):
        est = [d["estimate_m"] for d in flown if lo <= d["true_window_m"] < hi]
        band = f"{lo:g}-{hi:g} m" if math.isfinite(hi) else f">= {lo:g} m"
        print(f"| {band} | {len(est)} | {np.median(est):.2f} m |" if est else f"| {band} | 0 | - |")
    print(
        "\n| crash class | crashes | what it hit, in view at one of the last 3 decisions "
        "| there, estimate / truth (median) |"
    )
    print("|---|---|---|---|")
    for c in CLASSES:
        these = [x for x in crashes if x["class"] == c]
        seen = [x for x in these if x["hit"]["last_seen"] is not None]
        ratio = [x["hit"]["last_seen"]["estimate_m"] / x["hit"]["last_seen"]["true_m"] for x in seen]
        med = f"{np.median(ratio):.2f}" if ratio else "-"
        print(f"| {c} | {len(these)} | {len(seen)} | {med} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "msf_m": msf, "crashes": crashes}, f, indent=1)


def what_it_hit(env: Any, frames: Any) -> dict[str, Any]:
    """The obstacle at the contact and where it lay at each of the last decisions (oldest first):
    body frame (ahead, right, up; m), bearing off the heading, and where it was in the camera's
    view, the estimate and the truth at its pixel; ``last_seen``: the latest of those in view."""
    from shared.camera import HFOV_DEG, VFOV_DEG

    u = env.unwrapped
    point, size = u.world.nearest_obstacle(u.vehicle.pos)
    cam_ahead = float(u.world.camera.offset_m[0])
    tx, ty = math.tan(math.radians(HFOV_DEG / 2)), math.tan(math.radians(VFOV_DEG / 2))
    rows: list[dict[str, Any]] = []
    for pos, yaw_deg, est, truth in frames:
        # Yaw is clockwise seen from above: heading (cos, -sin) in the world's x, y.
        psi = math.radians(yaw_deg)
        hx, hy = math.cos(psi), -math.sin(psi)
        d = point - pos
        ahead, right, up = d[0] * hx + d[1] * hy, d[0] * hy - d[1] * hx, float(d[2])
        z = ahead - cam_ahead
        row: dict[str, Any] = {
            "ahead_m": round(float(ahead), 3),
            "right_m": round(float(right), 3),
            "up_m": round(up, 3),
            "bearing_deg": round(math.degrees(math.atan2(right, ahead)), 1),
            "in_view": bool(z > 0 and abs(right) < z * tx and abs(up) < z * ty),
        }
        if row["in_view"]:
            for name, img in (("estimate_m", est), ("true_m", truth)):
                h, w = img.shape
                col = min(w - 1, int((0.5 + right / (z * tx) / 2) * w))
                line = min(h - 1, int((0.5 - up / (z * ty) / 2) * h))
                row[name] = round(float(img[line, col]), 3)
        rows.append(row)
    seen = [r for r in rows if r["in_view"]]
    return {
        "box_m": [round(float(x), 2) for x in size],
        "last": rows,
        "last_seen": seen[-1] if seen else None,
    }


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        sys.exit(130)
