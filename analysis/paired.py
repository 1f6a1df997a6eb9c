"""Two evaluations of the same seeded runs, compared run for run (what the selection rules report).

    .venv/bin/python -m analysis.paired CANDIDATE BASELINE [--arena ARENA]

Each is an output folder of ``gcs eval`` (its ``msf.json``, or ``msf.json.gz`` as committed).
Runs are paired by (arena, density, run): the same layout and start pose. Prints both means with
their standard errors, the mean of the paired differences (candidate - baseline) with its
standard error, and how many runs flew longer, shorter and the same. A flight is chaotic (one
changed decision gives a new flight), so the difference of two 40-run means has a standard error
of about 7 m at a 100 m cap: the pairing says how much of a gain the sets can tell.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
from pathlib import Path
from typing import Any


def read_runs(folder: Path) -> list[dict[str, Any]]:
    """The run records of a ``gcs eval`` output folder: its msf.json, or msf.json.gz as committed."""
    for p in (folder / "msf.json", folder / "msf.json.gz"):
        if p.is_file():
            raw = gzip.decompress(p.read_bytes()) if p.suffix == ".gz" else p.read_bytes()
            return list(json.loads(raw)["runs"])
    raise FileNotFoundError(f"{folder}: no msf.json or msf.json.gz (a `gcs eval --out` folder)")


def load_runs(folder: Path, policy: str | None = None) -> dict[tuple[str, str, int], dict[str, Any]]:
    """(arena, density, run) -> the run's record (:func:`read_runs`); of ``policy``'s runs, which
    must be given where the evaluation flew more than one policy."""
    runs = read_runs(folder)
    names = sorted({str(r.get("policy", "")) for r in runs})
    if policy is None and len(names) > 1:
        raise ValueError(f"{folder} flew policies {', '.join(names)}: name one (--policy)")
    return {
        (r["arena"], r.get("density", ""), int(r["run"])): r
        for r in runs
        if policy is None or r.get("policy") == policy
    }


def mean_se(xs: list[float]) -> tuple[float, float]:
    n = len(xs)
    m = sum(xs) / n
    if n < 2:
        return m, math.nan
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1) / n)


def compare(cand: dict[tuple[str, str, int], Any], base: dict[tuple[str, str, int], Any]) -> dict[str, Any]:
    keys = sorted(set(cand) & set(base))
    if not keys:
        raise ValueError("the two evaluations share no (arena, density, run)")
    for k in keys:
        if cand[k]["seed"] != base[k]["seed"] or cand[k]["start_index"] != base[k]["start_index"]:
            raise ValueError(f"run {k}: seeds or start poses differ, so the runs are not paired")
    c = [float(cand[k]["safe_flight_m"]) for k in keys]
    b = [float(base[k]["safe_flight_m"]) for k in keys]
    d = [x - y for x, y in zip(c, b, strict=True)]
    return {
        "runs": len(keys),
        "candidate": mean_se(c),
        "baseline": mean_se(b),
        "difference": mean_se(d),
        "longer": sum(x > 1e-6 for x in d),
        "shorter": sum(x < -1e-6 for x in d),
        "same": sum(abs(x) <= 1e-6 for x in d),
        "collisions": (
            sum(bool(cand[k]["collided"]) for k in keys),
            sum(bool(base[k]["collided"]) for k in keys),
        ),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("candidate", type=Path)
    ap.add_argument("baseline", type=Path)
    ap.add_argument("--arena", help="only this arena's runs (default: every arena both have)")
    ap.add_argument(
        "--policy", help="only this policy's runs, in both (needed where an evaluation flew several)"
    )
    args = ap.parse_args(argv)
    try:
        cand, base = load_runs(args.candidate, args.policy), load_runs(args.baseline, args.policy)
        if args.arena:
            cand = {k: v for k, v in cand.items() if k[0] == args.arena}
            base = {k: v for k, v in base.items() if k[0] == args.arena}
        r = compare(cand, base)
    except (FileNotFoundError, ValueError) as e:
        sys.stderr.write(f"analysis.paired: {e}\n")
        return 2
    (cm, cse), (bm, bse), (dm, dse) = r["candidate"], r["baseline"], r["difference"]
    cc, bc = r["collisions"]
    sys.stdout.write(
        f"{r['runs']} paired runs\n"
        f"  candidate {args.candidate}: {cm:.1f} ± {cse:.1f} m ({cc} collide)\n"
        f"  baseline  {args.baseline}: {bm:.1f} ± {bse:.1f} m ({bc} collide)\n"
        f"  candidate - baseline: {dm:+.1f} ± {dse:.1f} m "
        f"({r['longer']} longer, {r['shorter']} shorter, {r['same']} the same)\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
