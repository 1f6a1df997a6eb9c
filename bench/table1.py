"""Table I in spirit: training time with the depth view against the RGB view.

Reads two training runs' TensorBoard logs (same config, seed and budget, differing only in
``obs``), and reports for each: env steps and wall time until the moving average of the raw
episodic return first reaches a threshold, the mean steps/s, and the ratio. Also plots both
return curves against env steps.

    .venv/bin/python bench/table1.py --depth runs/dppo-meta --rgb runs/dppo-meta-rgb \
        --threshold 2000 --window 100 --out docs/img/table1-return.png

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
    run: Path, threshold: float, window: int, max_steps: int | None
) -> tuple[RunStats, np.ndarray, np.ndarray]:
    steps, wall, ret = load(run)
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--depth", type=Path, required=True, help="run directory trained with --obs depth")
    ap.add_argument("--rgb", type=Path, required=True, help="run directory trained with --obs rgb")
    ap.add_argument("--threshold", type=float, required=True, help="moving-average raw return to reach")
    ap.add_argument("--window", type=int, default=100, help="moving-average window (episodes)")
    ap.add_argument("--max-steps", type=int, help="compare only the first N env steps of each run")
    ap.add_argument("--out", type=Path, help="PNG of both return curves")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args()

    rows = {}
    curves = {}
    for name, run in (("depth", args.depth), ("rgb", args.rgb)):
        st, s, avg = stats(run, args.threshold, args.window, args.max_steps)
        rows[name] = st
        curves[name] = (s, avg)

    def fmt(v: float | None, unit: str) -> str:
        return "not reached" if v is None else f"{v:,.0f}{unit}"

    print(f"threshold: moving average ({args.window} episodes) of raw return >= {args.threshold:g}")
    print(
        f"{'obs':>5} | {'episodes':>8} | {'steps':>9} | {'wall':>8} | {'steps/s':>7} | "
        f"{'final avg':>9} | {'steps to thr':>12} | {'wall to thr':>11}"
    )
    for name, st in rows.items():
        print(
            f"{name:>5} | {st.episodes:>8} | {st.steps:>9,} | {st.wall_s / 60:>6.1f} m | {st.sps:>7.1f} | "
            f"{st.final_avg_return:>9.0f} | {fmt(st.steps_to_threshold, ''):>12} | "
            f"{fmt(None if st.wall_s_to_threshold is None else st.wall_s_to_threshold / 60, ' m'):>11}"
        )
    d, r = rows["depth"], rows["rgb"]
    if d.wall_s_to_threshold is not None and r.wall_s_to_threshold is not None:
        print(
            f"wall-time ratio depth/rgb to threshold: {d.wall_s_to_threshold / r.wall_s_to_threshold:.2f} "
            f"({100 * (1 - d.wall_s_to_threshold / r.wall_s_to_threshold):.0f} % less)"
        )
    elif d.wall_s_to_threshold is not None:
        print(
            f"depth reached the threshold in {d.wall_s_to_threshold / 60:.1f} min; rgb did not within "
            f"{r.wall_s / 60:.1f} min ({r.steps:,} steps): ratio is at most "
            f"{d.wall_s_to_threshold / r.wall_s:.2f}"
        )
    else:
        print("depth did not reach the threshold: no ratio")
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for name, (s, avg) in curves.items():
            ax.plot(s, avg, label=f"{name} view")
        ax.axhline(args.threshold, color="grey", ls="--", lw=1, label="threshold")
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"raw episodic return ({args.window}-episode moving average)")
        ax.set_title("D-PPO on meta arenas: depth view vs RGB view")
        ax.legend()
        fig.tight_layout()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out, dpi=120)
        print(f"wrote {args.out}")
    if args.json:
        args.json.write_text(json.dumps({k: asdict(v) for k, v in rows.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
