"""Which way round the hallway's loop the flights went: the issue's "clockwise against anticlockwise".

    .venv/bin/python -m analysis.loop_direction docs/results/reflex3/eval-student [more eval folders]

For each ``gcs eval`` output folder (``msf.json`` or ``msf.json.gz``), its hallway runs: the net
angle each path turns round the arena's centre (positive: anticlockwise, seen from above, x east
and y north), in its first 30 m and in all, and the distance flown each way round. The path is cut
into 10 m pieces and each piece counts for the way it turned round the centre. A start pose
turned 180 degrees (``--start-yaw-offset-deg 180``) sets a flight off the other way, but does not
make it stay that way: this says how far it flew each way.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from analysis.paired import load_runs

#: The hallway's centre (m): the middle of its 44 x 26 m floor (sim.arenas.HallwayConfig).
CENTRE = (22.0, 13.0)
#: Path pieces (m) that count for one direction each.
PIECE_M = 10.0


def _dtheta(p0: Sequence[float], p1: Sequence[float], centre: tuple[float, float]) -> float:
    a0 = math.atan2(p0[1] - centre[1], p0[0] - centre[0])
    a1 = math.atan2(p1[1] - centre[1], p1[0] - centre[0])
    return (a1 - a0 + math.pi) % (2 * math.pi) - math.pi


def directions(
    path: Sequence[Sequence[float]], centre: tuple[float, float] = CENTRE, first_m: float = 30.0
) -> dict[str, float]:
    """Net turn round ``centre`` (deg) in the first ``first_m`` and in all, and the metres flown
    anticlockwise and clockwise (by :data:`PIECE_M` pieces)."""
    total = first = piece = 0.0
    dist = piece_m = 0.0
    ccw = cw = 0.0
    first_done = False
    for p0, p1 in itertools.pairwise(path):
        d = _dtheta(p0, p1, centre)
        step = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
        total += d
        piece += d
        dist += step
        piece_m += step
        if not first_done:
            first += d
            first_done = dist >= first_m
        if piece_m >= PIECE_M:
            if piece > 0:
                ccw += piece_m
            else:
                cw += piece_m
            piece = piece_m = 0.0
    return {
        "first_deg": math.degrees(first),
        "net_deg": math.degrees(total),
        "anticlockwise_m": ccw,
        "clockwise_m": cw,
    }


def summarise(runs: dict[Any, dict[str, Any]]) -> dict[str, Any]:
    """The hallway runs of one evaluation: per run, and the sums."""
    per = {
        k[2]: directions(r["path"]) for k, r in sorted(runs.items()) if k[0] == "hallway" and r.get("path")
    }
    ccw = sum(v["anticlockwise_m"] for v in per.values())
    cw = sum(v["clockwise_m"] for v in per.values())
    return {
        "runs": per,
        "set_off_clockwise": sum(v["first_deg"] < 0 for v in per.values()),
        "clockwise_overall": sum(v["net_deg"] < 0 for v in per.values()),
        "anticlockwise_m": ccw,
        "clockwise_m": cw,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("evals", nargs="+", type=Path, help="gcs eval output folders with hallway runs")
    ap.add_argument("--policy", help="only this policy's runs (needed where an evaluation flew several)")
    args = ap.parse_args(argv)
    lines = [
        "| evaluation | hallway runs | set off clockwise (first 30 m) | clockwise overall | "
        "flown anticlockwise / clockwise |",
        "|---|---|---|---|---|",
    ]
    for folder in args.evals:
        try:
            s = summarise(load_runs(folder, args.policy))
        except (FileNotFoundError, ValueError) as e:
            sys.stderr.write(f"analysis.loop_direction: {e}\n")
            return 2
        n = len(s["runs"])
        if not n:
            sys.stderr.write(f"analysis.loop_direction: {folder}: no hallway runs with paths\n")
            return 2
        both = s["anticlockwise_m"] + s["clockwise_m"]
        lines.append(
            f"| {folder} | {n} | {s['set_off_clockwise']} | {s['clockwise_overall']} | "
            f"{s['anticlockwise_m']:.0f} m / {s['clockwise_m']:.0f} m "
            f"({s['clockwise_m'] / both:.1%} clockwise) |"
        )
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
