"""``python -m analysis.arenas_report``: maps, statistics, screenshots and reference MSF bands per arena.

Writes ``docs/arenas.md`` and ``docs/img/arena-<name>.png`` (top-down map with the fixed start
poses and one random flight) and ``docs/img/arena-<name>-view.png`` (the camera at start 0).
The reference bands are Mean Safe Flight over ``--runs`` flights from the arena's fixed, seeded
start poses (``reset(options={"start_index": i})``) for two trivial policies: uniformly random
actions, and always straight ahead (action 24), and a reactive oracle that steers at the reward's
free-space centroid (ground-truth depth) to show what each arena allows. A trained policy is
worth something only above the first two. ``meta`` draws a new layout per flight.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from shared.baselines import RandomActor, StraightActor
from shared.logs import setup_logging
from shared.msf import FlightAccount, MsfSummary, summarise
from sim.arenas import arena_stats
from sim.env import MavNavEnv

log = logging.getLogger(__name__)

#: (label, arena, density)
ARENA_SET = (
    ("hallway", "hallway", "medium"),
    ("testbed-low", "testbed", "low"),
    ("testbed-medium", "testbed", "medium"),
    ("testbed-high", "testbed", "high"),
    ("warehouse", "warehouse", "medium"),
    ("meta", "meta", "medium"),
)


@dataclass
class ArenaReport:
    label: str
    stats: dict[str, float]
    random: MsfSummary
    straight: MsfSummary
    centre: MsfSummary
    map_png: str
    view_png: str


def centre_action(centre: tuple[float, float] | None) -> int:
    """Steer at the free-space centroid the reward uses (ground truth: an oracle-ish baseline)."""
    if centre is None:
        return 3 * 7 + 6  # nothing free in view: turn right hard, level
    dx, dy = (centre[0] - 63.5) / 63.5, (centre[1] - 63.5) / 63.5
    col = int(np.clip(round(3 + dx * 6), 0, 6))
    row = int(np.clip(round(3 + dy * 3), 0, 6))
    return row * 7 + col


def fly(env: MavNavEnv, policy: str, runs: int, max_steps: int) -> list[FlightAccount]:
    """``runs`` flights from the seeded start poses; ``random``/``straight`` are ``gcs eval``'s own
    baselines (``shared.baselines``: the same draws, restarted from seed 0 for each arena)."""
    flights = []
    actor = RandomActor(0) if policy == "random" else StraightActor()
    for i in range(runs):
        obs, info = env.reset(seed=i, options={"start_index": i})
        for _ in range(max_steps):
            if policy == "centre":
                a = centre_action(info["free_centre"])
            else:
                a, _ = actor.act(obs[0])
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        flights.append(env.account)
    return flights


def draw_map(env: MavNavEnv, flights: list[FlightAccount], starts: int, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = env.arena_map()
    x0, x1, y0, y1 = m.extent
    fig, ax = plt.subplots(figsize=(7, 7 * (y1 - y0) / (x1 - x0) + 0.6), dpi=90)
    ax.imshow(m.occupancy, origin="lower", extent=m.extent, cmap="Greys", vmin=0, vmax=1.3)
    for i in range(starts):
        p = env.start_pose(i)
        ax.plot(p.x, p.y, marker="*", color="green", markersize=10)
    for f in flights:
        xy = np.array([(x, y) for x, y, _ in f.path])
        ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", linewidth=1.0)
        if f.collided:
            ax.plot(xy[-1, 0], xy[-1, 1], marker="*", color="red", markersize=9)
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report_one(
    label: str,
    arena: str,
    density: str,
    runs: int,
    max_steps: int,
    centre_runs: int,
    centre_steps: int,
    img_dir: Path,
) -> ArenaReport:
    env = MavNavEnv(arena=arena, density=density, seed=0, max_steps=max_steps, layout_every=1)
    try:
        rnd = fly(env, "random", runs, max_steps)
        straight = fly(env, "straight", runs, max_steps)
        env.max_steps = centre_steps
        centre = fly(env, "centre", centre_runs, centre_steps)
        env.max_steps = max_steps
        # Map and screenshot of the seed-0 layout (meta: the layout of the first flight).
        env.reset(seed=0, options={"start_index": 0})
        stats = arena_stats(env.spec_arena)
        map_png = img_dir / f"arena-{label}.png"
        view_png = img_dir / f"arena-{label}-view.png"
        first = fly(env, "random", 1, max_steps) if arena == "meta" else rnd[:3]
        env.reset(seed=0, options={"start_index": 0})
        draw_map(
            env, first, 1 if arena == "meta" else runs, map_png, f"{label}: fixed starts, random flights"
        )
        rgb, _ = env.render_rgbd(320, 240)
        cv2.imwrite(str(view_png), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return ArenaReport(
            label, stats, summarise(rnd), summarise(straight), summarise(centre), map_png.name, view_png.name
        )
    finally:
        env.close()


def markdown(
    reports: list[ArenaReport], runs: int, max_steps: int, centre_runs: int, centre_steps: int, seconds: float
) -> str:
    lines = [
        "# Arenas",
        "",
        "Generated by `python -m analysis.arenas_report` (do not edit by hand; rerun it). Every arena is a",
        "list of axis-aligned boxes built from a config dataclass and a seed (`sim/arenas.py`);",
        "`ArenaSpec.to_json()` writes one out and `MavNav-v0` accepts the JSON file as `arena=`.",
        "`meta` (the training distribution) quantises lengths to 0.25 m and draws heights and clutter",
        "sizes from short lists (`MetaConfig`), so about 120 meshes serve every layout: pybullet never",
        "frees a mesh, and a new layout moves pooled bodies instead of creating any. Two opt-in",
        "families change its layouts: `corridor_p` (rows or columns of 2.5-3.5 m corridors between the",
        "rooms) and `loop_p` (corridors round one or two solid blocks, as the hallway's run round its",
        "two; the blocks are laid in strips of catalogue widths).",
        "Maps show the flight band (0.3-2.8 m; hallway 0.3-2.3 m, under its door lintels) from above:",
        "grey = occupied, green stars = the fixed,",
        "seeded start poses (`reset(options={'start_index': i})`), blue = random-policy flights,",
        "red stars = their collisions.",
        "",
        f"Reference bands: Mean Safe Flight (m) over {runs} flights from start poses 0..{runs - 1}, cap",
        f"{max_steps} steps of 0.4 m, for uniformly random actions and for always-straight (action 24).",
        "A policy is worth something only above both. `meta` draws a new layout for each flight.",
        f"The last column is a reactive oracle over {centre_runs} flights capped at {centre_steps} steps",
        f"({centre_steps * 0.4:.0f} m): it steers at the free-space centroid the reward is computed from",
        "(ground-truth depth), so it shows what the arena and the reward allow rather than a target.",
        "",
        "| arena | floor m2 | free m2 | height m | obstacles | random MSF mean [min, max] "
        "| straight MSF mean [min, max] | free-centre oracle MSF mean [min, max] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        s = r.stats
        lines.append(
            f"| {r.label} | {s['floor_m2']:.0f} | {s['free_m2']:.0f} | {s['height_m']:.1f} "
            f"| {s['obstacles']:.0f} | "
            f"{r.random.mean_m:.1f} [{r.random.min_m:.1f}, {r.random.max_m:.1f}] | "
            f"{r.straight.mean_m:.1f} [{r.straight.min_m:.1f}, {r.straight.max_m:.1f}] | "
            f"{r.centre.mean_m:.0f} [{r.centre.min_m:.0f}, {r.centre.max_m:.0f}] |"
        )
    lines.append("")
    for r in reports:
        extra = {
            k: v
            for k, v in r.stats.items()
            if k not in ("floor_m2", "free_m2", "height_m", "obstacles", "boxes")
        }
        lines += [
            f"## {r.label}",
            "",
            f"![map of {r.label}](img/{r.map_png}) ![camera view in {r.label}](img/{r.view_png})",
            "",
            "Stats: " + ", ".join(f"{k} {v:g}" for k, v in r.stats.items() if k not in extra) + ".",
            ("Layout: " + ", ".join(f"{k.replace('_', ' ')} {v:g}" for k, v in extra.items()) + ".")
            if extra
            else "",
            f"Random policy: MSF {r.random.mean_m:.1f} m (max {r.random.max_m:.1f}), mean reach "
            f"{r.random.mean_reach_m:.1f} m, {r.random.collisions}/{r.random.runs} collided. "
            f"Straight: MSF {r.straight.mean_m:.1f} m (max {r.straight.max_m:.1f}).",
            "",
        ]
    lines.append(f"_Generated in {seconds:.0f} s._")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, prog="python -m analysis.arenas_report", description=__doc__
    )
    ap.add_argument("--out", type=Path, default=Path("docs"), help="docs folder (default docs)")
    ap.add_argument("--runs", type=int, default=10, help="flights per policy and arena")
    ap.add_argument("--max-steps", type=int, default=2000, help="step cap per flight")
    ap.add_argument("--oracle-runs", type=int, default=5, help="flights of the free-centre oracle per arena")
    ap.add_argument("--oracle-steps", type=int, default=1000, help="step cap of the oracle's flights")
    ap.add_argument("-v", "--verbose", action="count", default=0)
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    img = args.out / "img"
    img.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    reports = []
    for label, arena, density in ARENA_SET:
        r = report_one(
            label, arena, density, args.runs, args.max_steps, args.oracle_runs, args.oracle_steps, img
        )
        log.info(
            "%s: random MSF %.1f m, straight %.1f m, oracle %.0f m",
            label,
            r.random.mean_m,
            r.straight.mean_m,
            r.centre.mean_m,
        )
        reports.append(r)
    seconds = time.perf_counter() - t0
    text = markdown(reports, args.runs, args.max_steps, args.oracle_runs, args.oracle_steps, seconds)
    (args.out / "arenas.md").write_text(text)
    log.info("wrote %s", args.out / "arenas.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
