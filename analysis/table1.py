"""Table I in spirit: training time with the depth view against the RGB view.

Reads pairs of training runs' TensorBoard logs (per seed: same config, seed and schedules,
differing only in ``obs``), and reports for each run: env steps and wall time until the moving
average of the raw episodic return first reaches a threshold, and the mean steps/s; for each pair
the ratio (a bound where RGB never got there), and across seeds their geometric mean. Also plots
the return curves against env steps. ``make table1`` is the published comparison.

    .venv/bin/python -m analysis.table1 --depth runs/a-depth --rgb runs/a-rgb \
        --depth runs/b-depth --rgb runs/b-rgb --threshold 1000 --out docs/img/table1-return.png

The paper reports 6 h (depth) against 68 h (RGB), 91 % less, to a return of about 800 on its
reward scale; our reward's per-episode scale differs (episodes here are up to 1000 steps), so the
threshold is a stated parameter of the comparison, not the paper's number.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class RunStats:
    run: str
    episodes: int
    steps: int
    wall_s: float
    sps: float
    final_avg_return: float
    steps_to_threshold: int | None
    wall_s_to_threshold: float | None


def load(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
    ea.Reload()
    ev = ea.Scalars("charts/episodic_return")
    if not ev:
        raise SystemExit(f"{run}: no charts/episodic_return in {run / 'tb'}")
    steps = np.array([e.step for e in ev], dtype=np.int64)
    wall = np.array([e.wall_time for e in ev], dtype=np.float64)
    ret = np.array([e.value for e in ev], dtype=np.float64)
    order = np.argsort(steps, kind="stable")
    return steps[order], wall[order] - wall.min(), ret[order]


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x)
    for i in range(len(x)):
        lo = max(0, i + 1 - window)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def stats(
    run: Path,
    logged: tuple[np.ndarray, np.ndarray, np.ndarray],
    threshold: float,
    window: int,
    max_steps: int | None,
) -> tuple[RunStats, np.ndarray, np.ndarray]:
    """``logged``: the run's (steps, wall, return) from :func:`load`."""
    steps, wall, ret = logged
    if max_steps is not None:
        keep = steps <= max_steps
        steps, wall, ret = steps[keep], wall[keep], ret[keep]
    avg = moving_average(ret, window)
    # Only count once the window is full, so a lucky first episode does not pass for learning.
    hit = np.nonzero((avg >= threshold) & (np.arange(len(avg)) >= window - 1))[0]
    first = int(hit[0]) if len(hit) else None
    return (
        RunStats(
            run=str(run),
            episodes=len(ret),
            steps=int(steps[-1]),
            wall_s=float(wall[-1]),
            sps=float(steps[-1] / max(wall[-1], 1e-9)),
            final_avg_return=float(avg[-1]),
            steps_to_threshold=int(steps[first]) if first is not None else None,
            wall_s_to_threshold=float(wall[first]) if first is not None else None,
        ),
        steps,
        avg,
    )


def _seed(run: Path) -> str:
    """The run's seed from its config.json, for the plot legend."""
    try:
        return f"seed {json.loads((run / 'config.json').read_text())['seed']}"
    except (OSError, ValueError, KeyError):
        return run.name


def _fmt(v: float | None, unit: str = "", scale: float = 1.0) -> str:
    return "not reached" if v is None else f"{v / scale:,.1f}{unit}" if unit else f"{v / scale:,.0f}"


def compare_pair(d: RunStats, r: RunStats) -> dict[str, Any]:
    """Depth against RGB for one seed: the ratios, or a bound where RGB never got there."""
    out: dict[str, Any] = {"steps_ratio": None, "wall_ratio": None, "bound": False}
    if d.steps_to_threshold is None:
        return out
    if r.steps_to_threshold is not None and r.wall_s_to_threshold is not None:
        out["steps_ratio"] = r.steps_to_threshold / d.steps_to_threshold
        out["wall_ratio"] = (d.wall_s_to_threshold or 0.0) / r.wall_s_to_threshold
    else:
        # RGB had not reached it by the end of the compared budget: depth is at least this much faster.
        out["steps_ratio"] = r.steps / d.steps_to_threshold
        out["wall_ratio"] = (d.wall_s_to_threshold or 0.0) / max(r.wall_s, 1e-9)
        out["bound"] = True
    return out


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--depth",
        type=Path,
        action="append",
        required=True,
        help="run trained with --obs depth (repeat per seed)",
    )
    ap.add_argument(
        "--rgb",
        type=Path,
        action="append",
        required=True,
        help="run trained with --obs rgb (same order of seeds)",
    )
    ap.add_argument("--threshold", type=float, required=True, help="moving-average raw return to reach")
    ap.add_argument("--window", type=int, default=100, help="moving-average window (episodes)")
    ap.add_argument("--max-steps", type=int, help="compare only the first N env steps of each run")
    ap.add_argument("--out", type=Path, help="PNG of the return curves")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args()
    if len(args.depth) != len(args.rgb):
        ap.error(f"{len(args.depth)} --depth runs but {len(args.rgb)} --rgb runs: give one of each per seed")

    pairs = []
    curves: list[tuple[str, int, np.ndarray, np.ndarray, str]] = []
    for i, (drun, rrun) in enumerate(zip(args.depth, args.rgb, strict=True)):
        dlog, rlog = load(drun), load(rrun)  # parsing a TensorBoard log is the slow part: once each
        # Each pair is compared over the budget both got (and at most --max-steps).
        budget = min(int(dlog[0][-1]), int(rlog[0][-1]))
        if args.max_steps is not None:
            budget = min(budget, args.max_steps)
        d, ds, davg = stats(drun, dlog, args.threshold, args.window, budget)
        r, rs, ravg = stats(rrun, rlog, args.threshold, args.window, budget)
        pairs.append({"budget_steps": budget, "depth": asdict(d), "rgb": asdict(r), **compare_pair(d, r)})
        curves += [("depth", i, ds, davg, _seed(drun)), ("rgb", i, rs, ravg, _seed(rrun))]

    print(f"threshold: moving average ({args.window} episodes) of raw return >= {args.threshold:g}")
    print(
        f"{'pair':>4} | {'obs':>5} | {'episodes':>8} | {'steps':>9} | {'wall':>8} | {'steps/s':>7} | "
        f"{'final avg':>9} | {'steps to thr':>12} | {'wall to thr':>11}"
    )
    for i, pr in enumerate(pairs):
        for name in ("depth", "rgb"):
            st = RunStats(**pr[name])
            print(
                f"{i:>4} | {name:>5} | {st.episodes:>8} | {st.steps:>9,} | {st.wall_s / 60:>6.1f} m | "
                f"{st.sps:>7.1f} | {st.final_avg_return:>9.0f} | {_fmt(st.steps_to_threshold):>12} | "
                f"{_fmt(st.wall_s_to_threshold, ' m', 60.0):>11}"
            )
    for i, pr in enumerate(pairs):
        if pr["steps_ratio"] is None:
            print(
                f"pair {i}: depth did not reach the threshold within {pr['budget_steps']:,} steps: no ratio"
            )
            continue
        rel = ">=" if pr["bound"] else "="
        print(
            f"pair {i} ({pr['depth']['run']} vs {pr['rgb']['run']}, {pr['budget_steps']:,} steps compared): "
            f"RGB/depth env steps to threshold {rel} {pr['steps_ratio']:.2f}x; depth wall time "
            f"{'<=' if pr['bound'] else '='} {pr['wall_ratio']:.2f} of RGB's "
            f"({100 * (1 - pr['wall_ratio']):.0f} % less{' or better' if pr['bound'] else ''})"
        )
    ratios = [pr["steps_ratio"] for pr in pairs if pr["steps_ratio"] is not None]
    if len(ratios) > 1:
        gm = float(np.exp(np.mean(np.log(ratios))))
        some_bound = any(pr["bound"] for pr in pairs if pr["steps_ratio"] is not None)
        print(
            f"over {len(ratios)} seeds: geometric mean of the env-step ratio "
            f"{'>=' if some_bound else '='} {gm:.2f}x (min {min(ratios):.2f}x, max {max(ratios):.2f}x)"
        )
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        styles = ["-", "--", ":", "-."]
        for name, i, s, avg, seed in curves:
            ax.plot(
                s,
                avg,
                ls=styles[i % len(styles)],
                color="tab:blue" if name == "depth" else "tab:orange",
                label=f"{name} view, {seed}",
            )
        ax.axhline(args.threshold, color="grey", ls=(0, (1, 3)), lw=1, label="threshold")
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"raw episodic return ({args.window}-episode moving average)")
        ax.set_title("D-PPO on meta arenas: depth view vs RGB view")
        ax.legend(fontsize=8)
        fig.tight_layout()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out, dpi=120)
        print(f"wrote {args.out}")
    if args.json:
        args.json.write_text(
            json.dumps({"threshold": args.threshold, "window": args.window, "pairs": pairs}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
