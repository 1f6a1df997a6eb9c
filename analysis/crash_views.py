"""What the policy saw before it crashed: the last views, its choices and the free space in them.

Flies the evaluation's seeded runs (same start poses as ``gcs eval``, simulator depth, step mode)
and, for every run that collides before ``--cap-m``, keeps the last ``--last`` decisions: the
view, the action (yaw, climb), the policy's top probability and the free-space centre the reward
uses (``None`` when no region of the view is free beyond 2 m). Writes a figure (one row per crash,
oldest view left) and a Markdown table, and prints the table, with the shares of left, straight
and right turns over every decision of every run (a policy that turns one way only can fly a
loop in one direction only).

    .venv/bin/python -m analysis.crash_views --arena hallway --cap-m 100 --out docs/results/crashes
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from gcs.evaluation.runner import Actor, EvalSpec, RunRecord, eval_contract, fly, make_actor, sim_truth_view
from shared.grid import ActionGrid
from shared.logs import setup_logging

log = logging.getLogger("analysis.crash_views")
REPO = Path(__file__).resolve().parents[1]


@dataclass
class Decision:
    view: np.ndarray
    action: int
    p_max: float
    free_centre: tuple[float, float] | None
    pose: tuple[float, float, float, float]


@dataclass
class Crash:
    run: int
    start: tuple[float, float, float, float]
    flown_m: float
    steps: int
    last: list[Decision]


def swept_deg(xy: np.ndarray, centre: tuple[float, float]) -> float:
    """Net angle the path turns around ``centre``, degrees (positive = anticlockwise seen from above)."""
    a = np.unwrap(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    return float(np.degrees(a[-1] - a[0]))


def fly_run(
    env: gym.Env,
    actor: Actor,
    run: int,
    seed: int,
    spec: EvalSpec,
    keep: int,
    actions: list[int],
    label: dict[str, Any],
) -> tuple[RunRecord, Crash | None]:
    """One evaluation run (the evaluator's own loop); the crash, if any, with its last decisions."""
    recent: deque[Decision] = deque(maxlen=keep)
    starts: list[tuple[float, float, float, float]] = []

    def observe(view: np.ndarray, action: int, probs: np.ndarray, info: dict[str, Any]) -> None:
        x, y, z, yaw = (float(v) for v in info["pose"])
        pose = (x, y, z, yaw)
        if not starts:
            starts.append(pose)
        recent.append(Decision(view, action, float(np.max(probs)), info["free_centre"], pose))
        actions.append(action)

    rec = fly(
        env, actor, sim_truth_view, seed=seed, start_index=run, cap_m=spec.cap_m,
        max_steps=spec.steps_limit(), label={**label, "run": run}, observer=observe,
    )  # fmt: skip
    if not rec.collided:
        return rec, None
    return rec, Crash(run, starts[0], rec.safe_flight_m, rec.steps, list(recent))


def table(crashes: list[Crash], grid: ActionGrid) -> str:
    rows = [
        "| run | start (x, y, yaw) | flown m | steps | last yaws, deg (oldest first) "
        "| views with free space |",
        "|---|---|---|---|---|---|",
    ]
    for c in crashes:
        yaws = ", ".join(f"{grid.decode(d.action).yaw_deg:+d}" for d in c.last)
        free = sum(d.free_centre is not None for d in c.last)
        sx, sy, _, syaw = c.start
        rows.append(
            f"| {c.run} | ({sx:.1f}, {sy:.1f}, {syaw:.0f}) | {c.flown_m:.1f} | {c.steps} | {yaws} "
            f"| {free}/{len(c.last)} |"
        )
    return "\n".join(rows)


def figure(crashes: list[Crash], grid: ActionGrid, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = max(len(c.last) for c in crashes)
    fig, axes = plt.subplots(len(crashes), k, figsize=(2.2 * k, 2.4 * len(crashes)), squeeze=False)
    for row, c in zip(axes, crashes, strict=True):
        for j, ax in enumerate(row):
            ax.set_xticks([])
            ax.set_yticks([])
            i = j - (k - len(c.last))
            if i < 0:
                ax.axis("off")
                continue
            d = c.last[i]
            ax.imshow(d.view, cmap="magma_r", vmin=0, vmax=255)  # near = dark
            m = grid.decode(d.action)
            n = grid.steps
            # Where the chosen action points, on the view's grid of 7 x 7 directions.
            cx, cy = (m.col + 0.5) * 128 / n, (m.row + 0.5) * 128 / n
            ax.plot(cx, cy, marker="x", color="cyan", ms=9, mew=2)
            if d.free_centre is not None:
                ax.plot(*d.free_centre, marker="o", mfc="none", color="lime", ms=9, mew=2)
            ax.set_title(f"t-{len(c.last) - i}: yaw {m.yaw_deg:+d}, p {d.p_max:.2f}", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"run {c.run}\n{c.flown_m:.1f} m", fontsize=8)
    fig.suptitle(title + "\ncyan x: chosen move; green o: free-space centre (none = nothing free beyond 2 m)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=str(REPO / "models" / "policy" / "dppo.pt"))
    ap.add_argument("--arena", default="hallway")
    ap.add_argument("--density", default="medium")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cap-m", type=float, default=100.0, help="runs flying this far count as no crash")
    ap.add_argument("--last", type=int, default=6, help="decisions kept before each crash")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    setup_logging()
    spec = EvalSpec(
        arenas=[(args.arena, args.density)],
        policies=[args.policy],
        runs=args.runs,
        seed=args.seed,
        cap_m=args.cap_m,
    )
    name, actor = make_actor(args.policy, eval_contract(spec), args.seed)
    label = {
        "arena": args.arena,
        "density": args.density,
        "policy": name,
        "depth": "sim-truth",
        "mode": "step",
    }
    grid = ActionGrid()
    # As the evaluator makes it (caps only truncate), so run i flies `gcs eval`'s run i's path.
    env = gym.make(
        spec.env_id, arena=args.arena, density=args.density, seed=args.seed, obs="depth", mode="step",
        max_steps=spec.steps_limit(), cap_m=spec.cap_m,
    )  # fmt: skip
    crashes: list[Crash] = []
    actions: list[int] = []
    swept: list[str] = []
    try:
        x0, x1, y0, y1 = env.unwrapped.spec_arena.extent  # type: ignore[attr-defined]
        centre = ((x0 + x1) / 2, (y0 + y1) / 2)
        for run in range(args.runs):
            rec, c = fly_run(env, actor, run, args.seed + run, spec, args.last, actions, label)
            what = "no crash before the cap" if c is None else f"crash at {c.flown_m:.1f} m"
            log.info("run %d: %s", run, what)
            swept.append(
                f"{run}: {swept_deg(np.array(rec.path), centre):+.0f}{'' if c is None else ' (crash)'}"
            )
            if c is not None:
                crashes.append(c)
    finally:
        env.close()
    args.out.mkdir(parents=True, exist_ok=True)
    head = (
        f"{name} in {args.arena} ({args.density}), simulator depth, step mode: {len(crashes)} of "
        f"{args.runs} runs crash within {args.cap_m:g} m"
    )
    yaw = np.array([grid.decode(a).yaw_deg for a in actions])
    hard = grid.decode(grid.steps - 1).yaw_deg  # the grid's hardest turn (last column), degrees
    turns = (
        f"All {len(yaw)} decisions: {np.mean(yaw < 0):.1%} turn left, {np.mean(yaw == 0):.1%} straight, "
        f"{np.mean(yaw > 0):.1%} right; {np.mean(yaw == -hard):.1%} at the hardest left ({-hard:+d} deg), "
        f"{np.mean(yaw == hard):.1%} at the hardest right ({hard:+d} deg)."
    )
    turns += (
        " Net angle each run's path turned around the arena's centre, degrees (+ = anticlockwise "
        "seen from above): " + ", ".join(swept) + "."
    )
    md = f"{head}\n\n{turns}\n\n{table(crashes, grid)}\n" if crashes else f"{head}\n\n{turns}\n"
    (args.out / f"crashes_{args.arena}-{args.density}.md").write_text(md)
    if crashes:
        figure(crashes, grid, head, args.out / f"crashes_{args.arena}-{args.density}.png")
    sys.stdout.write(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
