"""How close was the wall when the policy hit it, and would a depth guard have saved the run?

    .venv/bin/python -m analysis.crash_clearance [--runs 20] [--seed 2000] [--depth sim-truth|student]
        [--depth-model models/student/metric.safetensors] [--guard-m 1.0 --guard-on sim-truth|estimate]

Flies a policy (default: the shipped one) through ``meta`` layouts with corridors (``--seed``
onwards: tuning layouts, not the validation seeds 1000-1079 selection rules use), step mode, 100 m
cap, as ``gcs eval`` does (the estimated view is the pilot's: 320x240 render -> camera JPEG q85 ->
the student -> view). At every decision it also reads the simulator's true depth and computes the
*clearance* of each of the 49 moves: the 5th percentile of the depth in the image window around
the move's direction (its yaw and climb, +-``--window-deg``). Printed per run that collides: the
moves and their true clearance over the last three decisions. The summary says how often the
chosen move's true clearance at the last decision was under one step (0.4 m: the obstacle was in
front, in view, and the move flew into it) and what the best move's was (whether any move could
still have avoided it).

``--guard-m M`` flies a depth guard: a move whose clearance is under ``M`` is vetoed, and the
policy's most likely move that is clear is flown instead (the clearest one when none is);
``--guard-on`` picks the depth it reads: ``estimate`` (the pilot's own depth, needs a metric
``--depth student``) or ``sim-truth`` (an upper bound: what a perfect depth would buy).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import numpy as np

from gcs.pilot.reflex import Reflex, ReflexConfig
from shared.grid import ActionGrid

CLEARANCE_PCT = 5.0


def clearances(depth_m: np.ndarray, grid: ActionGrid, window_deg: float) -> np.ndarray:
    """Per move: a low percentile of ``depth_m`` (metres, HxW, the camera's FOV) in its direction:
    the pilot's reflex's own measure (``gcs.pilot.reflex``)."""
    cfg = ReflexConfig(window_deg=window_deg, percentile=CLEARANCE_PCT)
    return Reflex(cfg, grid).clearances(depth_m)


class _Recording:
    """A depth backend that keeps its last estimate (the guard reads the pilot's own depth)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.kind = inner.kind
        self.span_min = inner.span_min
        self.name = getattr(inner, "name", "?")
        self.last: np.ndarray | None = None

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        self.last = np.asarray(self.inner.estimate(rgb))
        return self.last


def main() -> None:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--policy", default="models/policy/dppo.pt", help="(default: models/policy/dppo.pt)")
    ap.add_argument("--runs", type=int, default=20, help="layouts, one run each (default: 20)")
    ap.add_argument("--seed", type=int, default=2000, help="first layout seed (default: 2000)")
    ap.add_argument(
        "--depth", choices=("sim-truth", "student"), default="sim-truth", help="(default: sim-truth)"
    )
    ap.add_argument(
        "--depth-model",
        help="student file (default: the shipped one the policy's view needs: relative for version 1)",
    )
    ap.add_argument(
        "--window-deg", type=float, default=11.0, help="half width of a move's window (default: 11)"
    )
    ap.add_argument(
        "--guard-m", type=float, default=0.0, help="veto moves with less clearance (default: 0, off)"
    )
    ap.add_argument(
        "--guard-on", choices=("estimate", "sim-truth"), default="estimate", help="(default: estimate)"
    )
    ap.add_argument("--cap-m", type=float, default=100.0, help="(default: 100)")
    ap.add_argument("--json", help="also write the per-run figures here")
    args = ap.parse_args()

    import gymnasium as gym
    import torch

    from gcs.depth import DepthOptions
    from gcs.evaluation.runner import fly
    from gcs.policy.files import load_policy
    from gcs.train.estimated import PilotView
    from shared.sim_env import extras

    torch.set_num_threads(1)
    pol = load_policy(args.policy)
    grid = ActionGrid()
    env_kw: dict[str, Any] = {"meta": {"corridor_p": 0.4}, "view_version": pol.view.version}
    env = gym.make("sim:MavNav-v0", arena="meta", mode="step", max_steps=1000, **env_kw)
    backend = None
    if args.depth == "student":
        opts = DepthOptions(model=args.depth_model, engine="onnxruntime")
        backend = _Recording(opts.build("student", "cpu", metric=pol.view.version >= 2))
        pilot = PilotView(backend, view=pol.view)
    if args.guard_m > 0 and args.guard_on == "estimate" and (backend is None or backend.kind != "metric"):
        ap.error(
            "--guard-on estimate needs a metric estimate: --depth student --depth-model <a metric student>"
        )
    seen: dict[str, Any] = {}

    def view_fn(e: Any, obs: np.ndarray) -> np.ndarray:
        rgb, depth = extras(e).render_rgbd(320, 240)
        seen["truth"] = np.asarray(depth, dtype=np.float32)
        return np.asarray(obs)[0] if backend is None else pilot(rgb)

    class Guarded:
        def __init__(self) -> None:
            self.decisions = self.vetoes = 0
            self.last: list[tuple[int, float, float]] = []

        def act(self, view: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
            a, probs = pol.act(view)
            self.decisions += 1
            truth = clearances(seen["truth"], grid, args.window_deg)
            if args.guard_m > 0:
                if args.guard_on == "sim-truth":
                    read = truth
                else:  # a metric student's estimate of this very frame (checked at start)
                    assert backend is not None and backend.last is not None
                    read = clearances(backend.last, grid, args.window_deg)
                if read[a] < args.guard_m:
                    self.vetoes += 1
                    ok = read >= args.guard_m
                    a = int(np.argmax(np.where(ok, probs, -1.0))) if ok.any() else int(np.argmax(read))
            self.last = [*self.last[-2:], (int(a), float(truth[a]), float(truth.max()))]
            return a, probs

    actor = Guarded()
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    label = {"arena": "meta", "density": "medium", "policy": "p", "depth": args.depth, "mode": "step"}
    for i in range(args.runs):
        actor.last = []
        rec = fly(
            env, actor, view_fn, seed=args.seed + i, start_index=i, cap_m=args.cap_m, max_steps=1000,
            label={**label, "run": i},
        )  # fmt: skip
        rows.append({"seed": args.seed + i, "msf_m": round(rec.safe_flight_m, 2), "collided": rec.collided,
                     "last": actor.last if rec.collided else []})  # fmt: skip
        if rec.collided:
            steps = ", ".join(f"move {a} clear {c:.2f} m (best {b:.2f})" for a, c, b in actor.last)
            print(f"seed {args.seed + i}: collided at {rec.safe_flight_m:.1f} m; last decisions: {steps}")
    msf = np.array([r["msf_m"] for r in rows])
    crashes = [r for r in rows if r["collided"]]
    in_front = sum(1 for r in crashes if r["last"] and r["last"][-1][1] < grid.step_m)
    escapable = sum(1 for r in crashes if r["last"] and r["last"][-1][2] >= grid.step_m + 0.3)
    guard = f"guard {args.guard_m} m on {args.guard_on}" if args.guard_m > 0 else "no guard"
    print(
        f"\n{args.policy} on {args.depth}, {guard}, {args.runs} layouts from seed {args.seed}, "
        f"{args.cap_m:g} m cap ({time.monotonic() - t0:.0f} s):\n"
        f"| MSF ± SE | collisions | vetoed decisions | crashes with the chosen move's true clearance "
        f"< {grid.step_m} m at the last decision | ... where some move had >= {grid.step_m + 0.3:.1f} m |\n"
        f"|---|---|---|---|---|\n"
        f"| {msf.mean():.1f} ± {msf.std(ddof=1) / math.sqrt(len(msf)):.1f} m | {len(crashes)}/{len(rows)} "
        f"| {actor.vetoes / max(actor.decisions, 1):.1%} | {in_front}/{len(crashes)} "
        f"| {escapable}/{len(crashes)} |"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "runs": rows}, f, indent=1)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        sys.exit(130)
