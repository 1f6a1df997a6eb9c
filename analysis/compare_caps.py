"""Student-in-the-loop and rc-mode MSF against sim-truth step mode at the same cap.

The same seeded start poses fly the same path until the cap, so a sim-truth run capped at 5000 m
gives the 500 m-capped figure as ``min(safe_flight, 500)``. Reads the evaluations' ``msf.json``
(or ``msf.json.gz``) written by ``make eval-sim-truth eval-student eval-rc``.

    .venv/bin/python -m analysis.compare_caps --cap-m 500
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from analysis.paired import read_runs

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def runs(name: str) -> list[dict[str, Any]]:
    try:
        return read_runs(RESULTS / name)
    except FileNotFoundError:
        raise SystemExit(f"no msf.json(.gz) in {RESULTS / name}: run `make {name}` first") from None


def mean(rows: list[dict[str, Any]], arena: str, density: str, policy: str, cap: float) -> float:
    v = [
        min(r["safe_flight_m"], cap)
        for r in rows
        if (r["arena"], r["density"], r["policy"]) == (arena, density, policy)
    ]
    if not v:
        raise SystemExit(f"no runs for {arena}/{density}/{policy}")
    return float(np.mean(v))


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--cap-m", type=float, default=500.0)
    args = ap.parse_args()
    st, su, rc = runs("eval-sim-truth"), runs("eval-student"), runs("eval-rc")
    cap = args.cap_m
    print(f"| arena | policy | sim-truth step (cap {cap:g} m) | student step | student / sim-truth", end="")
    print(" | sim-truth rc |")
    print("|---|---|---|---|---|---|")
    arenas = sorted({(r["arena"], r["density"]) for r in su})
    for arena, density in arenas:
        for policy in sorted({r["policy"] for r in su}):
            a = mean(st, arena, density, policy, cap)
            b = mean(su, arena, density, policy, cap)
            c = mean(rc, arena, density, policy, cap)
            label = f"{arena} ({density})" if arena == "testbed" else arena
            print(f"| {label} | {policy} | {a:.1f} | {b:.1f} | {100 * b / a:.0f} % | {c:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
