"""How far the cheap ways of making an estimated-depth view are from the pilot's, and what each costs.

    .venv/bin/python -m analysis.estimated_views [--frames 150] [--policy models/policy/dppo.pt]

The pilot flying the simulator sees a 320x240 JPEG (quality 85) through the student depth
network. Training on estimated depth could render smaller or skip the JPEG to go faster: this
flies the shipped policy (30 % random moves, so near-wall views are in the sample) through
procedural ``meta`` arenas with new looks every episode and, at every frame, makes the view
every way. It prints, against the pilot's view: the mean and 95th percentile of
``|view - pilot view|`` (0..1 scale), how often the policy's chosen move is the same, and the
time per frame (render + codec + student + view). The load average is printed: the machine may
be shared.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=150, help="frames compared (default 150)")
    ap.add_argument("--policy", default="models/policy/dppo.pt", help="policy whose moves are compared")
    ap.add_argument("--seed", type=int, default=3, help="env seed (default 3)")
    args = ap.parse_args()

    import gymnasium as gym
    import torch

    from gcs.depth import make_backend
    from gcs.policy.files import load_policy
    from gcs.train.estimated import PilotView

    torch.set_num_threads(1)
    env = gym.make(
        "sim:MavNav-v0",
        arena="meta",
        obs="depth",
        max_steps=500,
        randomisation={"appearance": True, "lighting": True},
        meta={"corridor_p": 0.4},
    )
    depth = make_backend("student", engine="onnxruntime", threads=1)
    paths = {
        "320x240 JPEG q85 (the pilot's)": PilotView(depth, (320, 240), 85),
        "320x240 raw": PilotView(depth, (320, 240), None),
        "160x120 JPEG q85": PilotView(depth, (160, 120), 85),
        "160x120 raw": PilotView(depth, (160, 120), None),
        "128x96 raw (the student's input size)": PilotView(depth, (128, 96), None),
    }
    pol = load_policy(args.policy)
    rng = np.random.default_rng(args.seed)
    load = os.getloadavg()[0]
    diffs: dict[str, list[float]] = {k: [] for k in paths}
    agree = dict.fromkeys(paths, 0)
    times: dict[str, list[float]] = {k: [] for k in paths}
    obs, _ = env.reset(seed=args.seed)
    ref_key = next(iter(paths))
    for _ in range(args.frames):
        views = {}
        for k, pv in paths.items():
            t0 = time.perf_counter()
            views[k] = pv.render(env)
            times[k].append(1e3 * (time.perf_counter() - t0))
        ref = views[ref_key].astype(np.float32)
        a_ref = pol.act(views[ref_key])[0]
        for k, v in views.items():
            diffs[k].append(float(np.abs(v.astype(np.float32) - ref).mean() / 255.0))
            agree[k] += pol.act(v)[0] == a_ref
        a = int(rng.integers(49)) if rng.random() < 0.3 else pol.act(obs[0])[0]
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    n = args.frames
    print(f"estimated-depth views against the pilot's: {n} frames, load average {load:.2f} at start")
    print("| path | mean abs diff | p95 abs diff | same move | ms per frame (p50) |")
    print("|---|---|---|---|---|")
    for k in paths:
        print(
            f"| {k} | {np.mean(diffs[k]):.4f} | {np.percentile(diffs[k], 95):.4f} | "
            f"{100 * agree[k] / n:.1f} % | {np.percentile(times[k], 50):.1f} |"
        )


if __name__ == "__main__":
    main()
