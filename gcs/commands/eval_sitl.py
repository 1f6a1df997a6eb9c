"""``python -m gcs eval-sitl``: Mean Safe Flight through ``sim --tello`` -> ``edge`` -> ``gcs fly``.

Examples::

    python -m gcs eval-sitl --arena hallway --arena testbed:medium --runs 5 --cap-m 50 \\
        --compare --out docs/results/eval-sitl
    python -m gcs eval-sitl --runs 1 --cap-m 2 --out /tmp/sitl      # a one-minute smoke run

Real processes and real time (the vehicle flies its moves at the Tello's speeds, about 0.25 m/s
with the pilot's decision loop): a 50 m run takes a few minutes. ``--compare`` also flies the
same seeds and cap in process (``gcs eval``'s runner, same depth backend) and writes both side by
side in ``compare.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

from gcs.assets import shipped_policy
from gcs.pilot.reflex import ReflexConfig, add_reflex_args
from gcs.provenance import git_commit

log = logging.getLogger(__name__)

DEFAULT_POLICY = str(shipped_policy())


def _arena(text: str) -> tuple[str, str | None]:
    name, _, density = text.partition(":")
    return name, density or None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--policy", default=DEFAULT_POLICY, help=f"policy file or heuristic (default {DEFAULT_POLICY})"
    )
    parser.add_argument(
        "--arena", action="append", metavar="NAME[:DENSITY]", help="arena (repeatable; default hallway)"
    )
    parser.add_argument(
        "--density", default="medium", help="density where an --arena names none (default medium)"
    )
    parser.add_argument("--runs", type=int, default=5, help="runs per arena, start poses 0..N-1 (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="arena layout seed (default 0, as gcs eval's)")
    parser.add_argument("--cap-m", type=float, default=50.0, help="distance cap per run, m (default 50)")
    parser.add_argument(
        "--time-limit-s",
        type=float,
        default=None,
        help="flight seconds before a run is cut (default: cap / 0.1 m/s + 60 s)",
    )
    parser.add_argument(
        "--depth",
        default="student",
        choices=["student", "depth-anything", "onnx", "sim-truth"],
        help="the pilot's depth backend (default student)",
    )
    parser.add_argument(
        "--depth-engine",
        default="onnxruntime",
        choices=["torch", "onnxruntime"],
        help="how the student runs in the pilot (default onnxruntime)",
    )
    parser.add_argument(
        "--reflex",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the pilot flies with its reflex, as gcs fly does by default (the student is then the "
        "metric one); --no-reflex: without it (default: on)",
    )
    parser.add_argument(
        "--compare", action="store_true", help="also fly the same seeds and cap in process, side by side"
    )
    parser.add_argument("--no-plots", action="store_true", help="JSON and tables only")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_reflex_args(parser)


def run(args: argparse.Namespace) -> int:
    from gcs.evaluation.report import RunProgress, markdown_table, summary_rows, write_outputs
    from gcs.evaluation.runner import RunRecord
    from gcs.evaluation.sitl import SitlSpec, evaluate_sitl

    if args.runs < 1 or not args.cap_m > 0 or (args.time_limit_s is not None and args.time_limit_s <= 0):
        log.error("--runs must be >= 1, --cap-m and --time-limit-s > 0")
        return 2
    if args.policy != "heuristic" and not Path(args.policy).is_file():
        log.error("policy file not found: %s (expected a .pt policy file, or heuristic)", args.policy)
        return 2
    arenas = [(n, d or args.density) for n, d in map(_arena, args.arena or ["hallway"])]
    try:
        reflex_cfg = ReflexConfig.from_args(args)
    except ValueError as e:
        log.error("%s", e)
        return 2
    fly_args = ["--depth-engine", args.depth_engine] if args.depth == "student" else []
    fly_args += ["--reflex", *reflex_cfg.to_flags()] if args.reflex else ["--no-reflex"]
    spec = SitlSpec(
        arenas=arenas,
        policy=args.policy,
        runs=args.runs,
        seed=args.seed,
        cap_m=args.cap_m,
        time_limit_s=args.time_limit_s,
        depth=args.depth,
        fly_args=fly_args,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    code = git_commit()  # now: the tree may move on while a long evaluation runs
    runs = RunProgress(len(arenas) * args.runs)

    def progress(rec: RunRecord, why: str) -> None:
        log.info("%s", runs.line(rec, f", ended: {why}"))

    records, ends = evaluate_sitl(spec, out, progress)
    maps = _maps(arenas, args.seed) if not args.no_plots else {}
    meta = {
        "chain": "python -m sim --tello -> python -m edge -> python -m gcs fly",
        "cap_m": spec.cap_m,
        "runs": spec.runs,
        "seed": spec.seed,
        "depth": spec.depth,
        "policy": spec.policy,
        "reflex": dataclasses.asdict(reflex_cfg) if args.reflex else None,
        "arenas": [f"{a}:{d}" for a, d in arenas],
        "time_limit_s": spec.flight_limit_s(),
        "ended": ends,
        "wall_s": round(time.monotonic() - t0, 1),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        # The code it ran: a run is replayed decision for decision only at the same commit.
        "code": code,
    }
    write_outputs(records, maps, out, meta, plots=not args.no_plots)
    table = (out / "msf.md").read_text()
    if args.compare:
        from gcs.evaluation.runner import EvalSpec, evaluate

        backend = None
        if args.depth != "sim-truth":
            from gcs.depth import DepthOptions

            # The choice gcs fly makes: with the reflex, which reads metres, the metric student.
            extra = {"threads": 1} if args.depth == "student" else {}
            backend = DepthOptions(engine=args.depth_engine).build(args.depth, metric=args.reflex, **extra)
        inproc, _ = evaluate(
            EvalSpec(
                arenas=arenas,
                policies=[args.policy],
                runs=args.runs,
                seed=args.seed,
                cap_m=args.cap_m,
                depth=args.depth,
                reflex=args.reflex,
                reflex_options=reflex_cfg,
            ),
            backend,
        )
        rows = summary_rows(records) + summary_rows(inproc)
        text = (
            "Software in the loop (mode sitl-step) against the in-process evaluation (mode step) on the "
            f"same start poses, cap and depth backend.\n\n{markdown_table(rows, spec.cap_m)}"
        )
        (out / "compare.md").write_text(text)
        (out / "compare.json").write_text(
            json.dumps({"sitl": [r.to_dict() for r in records], "in_process": [r.to_dict() for r in inproc]})
        )
        table = text
    log.info("\n%s", table)
    return 0


def _maps(arenas: list[tuple[str, str]], seed: int) -> dict[str, object]:
    """The arenas' maps for the path plots, from the env the simulator builds them with."""
    import gymnasium as gym

    from shared.sim_env import ENV_ID

    maps: dict[str, object] = {}
    for arena, density in arenas:
        env = gym.make(ENV_ID, arena=arena, density=density, seed=seed, obs="depth")
        try:
            maps[f"{arena}:{density}"] = env.unwrapped.arena_map()  # type: ignore[attr-defined]
        finally:
            env.close()
    return maps
