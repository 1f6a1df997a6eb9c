"""Are the student depth network's errors steady from frame to frame? (before modelling them in training)

    .venv/bin/python -m analysis.estimator_errors [--steps 300] [--arena hallway --arena warehouse]
        [--depth-model models/student/metric.safetensors --view-version 2]

Flies the shipped policy on the simulator's true depth (so the path is a real flight, 0.4 m a
step) through held-out arenas and, at every step, makes both views of the same frame: the
simulator's (metric depth -> view) and the pilot's (320x240 render -> camera JPEG q85 -> the
student -> view). The error is ``e_t = pilot view - true view`` (0..1 scale, 128x128). Printed
per arena: the error's RMS, and the correlation of ``e_t`` with ``e_{t+k}`` for k = 1, 2, 5, 10
steps (pixel-wise, pooled over the flight), and that of its per-frame mean (a global bias). An
error model drawn independently per frame (as ``sim.env.EstimatorError`` is) has correlation 0
at every lag; the student's shows what a faithful one needs. Last column: the temporal part of
``sim.env.EstimatorError`` that reproduces the pixel correlations at lags 1 and 10
(``corr(k) = temporal_frac * temporal_rho ** k``).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

LAGS = (1, 2, 5, 10)


def corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else float("nan")


def temporal_fit(c1: float, c10: float) -> tuple[float, float]:
    """(temporal_frac, temporal_rho) with ``frac * rho**1 = c1`` and ``frac * rho**10 = c10``."""
    if not (c1 > 0 and c10 > 0):
        return 0.0, 0.0
    rho = min((c10 / c1) ** (1.0 / 9.0), 0.999)
    return min(c1 / rho, 1.0), rho


def main() -> None:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--arena", action="append", help="arena[:density] (repeatable; default hallway, warehouse)"
    )
    ap.add_argument("--steps", type=int, default=300, help="steps per arena (default 300)")
    ap.add_argument("--policy", default="models/policy/dppo.pt", help="policy that flies (on true depth)")
    ap.add_argument(
        "--depth-model",
        type=Path,
        help="student file (default: the shipped relative student; version 2 needs a metric one)",
    )
    ap.add_argument(
        "--view-version", type=int, default=1, choices=(1, 2), help="view contract of both views (default 1)"
    )
    args = ap.parse_args()

    import gymnasium as gym
    import torch

    from gcs.assets import shipped_student
    from gcs.depth import make_backend
    from gcs.policy.files import load_policy
    from gcs.train.estimated import PilotView
    from shared.view import contract_for_version

    torch.set_num_threads(1)
    pol = load_policy(args.policy)
    contract = contract_for_version(args.view_version)
    backend = make_backend("student", args.depth_model or shipped_student(), engine="onnxruntime", threads=1)
    if contract.needs_metric and backend.kind != "metric":
        ap.error(f"view version {args.view_version} needs metric depth; {backend.name} gives {backend.kind}")
    pv = PilotView(backend, view=contract)
    load = os.getloadavg()[0]
    rows = []
    for spec in args.arena or ["hallway", "warehouse"]:
        arena, _, density = spec.partition(":")
        env = gym.make(
            "sim:MavNav-v0",
            arena=arena,
            density=density or "medium",
            seed=0,
            obs="depth",
            view_version=args.view_version,
        )
        segments: list[list[np.ndarray]] = [[]]
        start = 0
        obs, _ = env.reset(seed=0, options={"start_index": start})
        for _ in range(args.steps):
            err = pv.render(env).astype(np.float32) / 255.0 - obs[0].astype(np.float32) / 255.0
            segments[-1].append(err)
            obs, _, terminated, truncated, _ = env.step(pol.act(obs[0])[0])
            if terminated or truncated:
                start += 1
                obs, _ = env.reset(seed=start, options={"start_index": start})
                segments.append([])
        env.close()
        errs = [np.stack(s) for s in segments if len(s) > max(LAGS)]
        allerr = np.concatenate(errs)
        row = {"arena": spec, "frames": len(allerr), "rms": float(np.sqrt((allerr**2).mean()))}
        for k in LAGS:
            a = np.concatenate([e[:-k] for e in errs])
            b = np.concatenate([e[k:] for e in errs])
            row[f"px{k}"] = corr(a, b)
            row[f"mean{k}"] = corr(a.mean(axis=(1, 2)), b.mean(axis=(1, 2)))
        rows.append(row)
    print(
        f"student view error against the true view, frame to frame (view version {args.view_version}, "
        f"{args.depth_model or 'shipped relative student'}, load average {load:.2f})"
    )
    lag_cols = " | ".join(f"corr lag {k}" for k in LAGS)
    print(
        f"| arena | frames | error RMS | {lag_cols} (pixels) | {lag_cols} (frame mean) "
        "| temporal_frac, temporal_rho |"
    )
    print("|---|---|---|" + "---|" * (2 * len(LAGS) + 1))
    for r in rows:
        px = " | ".join(f"{r[f'px{k}']:.2f}" for k in LAGS)
        mn = " | ".join(f"{r[f'mean{k}']:.2f}" for k in LAGS)
        frac, rho = temporal_fit(r["px1"], r["px10"])
        print(f"| {r['arena']} | {r['frames']} | {r['rms']:.3f} | {px} | {mn} | {frac:.2f}, {rho:.3f} |")


if __name__ == "__main__":
    main()
