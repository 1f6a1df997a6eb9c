"""``python -m gcs eval``: Mean Safe Flight over seeded runs, with baselines, a table and plots.

Examples::

    python -m gcs eval --policy models/dppo.pt --policy random --policy straight --policy heuristic \\
        --arena hallway --arena testbed:low --arena warehouse --runs 10 --cap-m 5000 --out runs/eval
    python -m gcs eval --policy runs/dppo-meta/policy.pt --depth student --out runs/eval-student
    python -m gcs eval --training-log runs/dppo-meta --out runs/eval    # the return curve only
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import time
from pathlib import Path

log = logging.getLogger(__name__)


def _arena(text: str) -> tuple[str, str | None]:
    name, _, density = text.partition(":")
    return name, density or None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from gcs.depth import add_depth_args
    from gcs.device import add_device_arg

    parser.add_argument(
        "--policy",
        action="append",
        metavar="PATH|random|straight|heuristic",
        help="policy to fly (repeatable; default: random, straight, heuristic); all share the start poses",
    )
    parser.add_argument(
        "--arena",
        action="append",
        metavar="NAME[:DENSITY]",
        help="arena (repeatable; default hallway), e.g. testbed:low",
    )
    parser.add_argument(
        "--density", default="medium", help="obstacle density when an --arena names none (default medium)"
    )
    parser.add_argument(
        "--runs", type=int, default=10, help="seeded runs per arena and policy (default 10, the paper's)"
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed: run i uses seed + i and start pose i")
    parser.add_argument("--cap-m", type=float, default=5000.0, help="distance cap per run, m (default 5000)")
    parser.add_argument(
        "--max-steps", type=int, default=None, help="step limit per run (default: from the cap)"
    )
    parser.add_argument("--mode", choices=["step", "rc"], default="step", help="motion mode (default step)")
    parser.add_argument(
        "--frame-size", default="320x240", help="RGB render size for non-sim-truth depth (WxH)"
    )
    parser.add_argument("--env-id", default="sim:MavNav-v0", help="Gymnasium env id")
    parser.add_argument("--env-kwargs", default="{}", help="extra env kwargs as JSON (e.g. randomisation)")
    parser.add_argument(
        "--training-log", metavar="RUN_DIR", action="append", help="also plot this run's return curve"
    )
    parser.add_argument(
        "--window", type=int, default=100, help="moving-average window of the return curve (episodes)"
    )
    parser.add_argument("--no-plots", action="store_true", help="JSON and table only")
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="processes flying (arena, policy) cells side by side; same records as 1 (default 1)",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_device_arg(parser)
    add_depth_args(parser)
    # Evaluation's default input is the simulator's own depth; the pilot's backends are opt-in.
    parser.set_defaults(depth="sim-truth")


def run(args: argparse.Namespace) -> int:
    from gcs.device import DeviceError, cuda_contexts_note, device_from_args
    from gcs.evaluation.report import plot_return_curve, write_outputs
    from gcs.evaluation.runner import EvalSpec, evaluate, evaluate_parallel

    try:
        device = device_from_args(args, "policies and depth")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    # Resolved once, as a string: worker processes get the same device through the spec and flags.
    args.device = str(device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, run_dir in enumerate(args.training_log or []):
        name = "return_curve.png" if i == 0 else f"return_curve_{i}.png"
        try:
            p = plot_return_curve(Path(run_dir), out / name, window=args.window)
            log.info("return curve: %s", p)
        except FileNotFoundError as e:
            log.error("%s", e)
            return 2
    if args.training_log and not args.policy and not args.arena:
        return 0
    try:
        w, h = (int(v) for v in args.frame_size.lower().split("x"))
        env_kwargs = json.loads(args.env_kwargs)
    except ValueError as e:
        log.error("bad --frame-size or --env-kwargs: %s", e)
        return 2
    arenas = [(n, d or args.density) for n, d in map(_arena, args.arena or ["hallway"])]
    spec = EvalSpec(
        arenas=arenas,
        policies=args.policy or ["random", "straight", "heuristic"],
        runs=args.runs,
        seed=args.seed,
        cap_m=args.cap_m,
        mode=args.mode,
        depth=args.depth,
        frame_size=(w, h),
        env_id=args.env_id,
        env_kwargs=env_kwargs,
        max_steps=args.max_steps,
        device=args.device,
    )
    note = cuda_contexts_note(args.device, args.jobs, len(spec.arenas) * len(spec.policies))
    if note:
        log.info("%s", note)
    backend = None
    factory = None
    if args.depth != "sim-truth":
        from gcs.depth import backend_from_args

        # Workers rebuild the backend from the flags (a loaded network does not cross processes);
        # the namespace loses the subcommand's module object, which does not pickle.
        flags = argparse.Namespace(**{k: v for k, v in vars(args).items() if not k.startswith("_")})
        factory = functools.partial(backend_from_args, flags)
        backend = factory()  # here too, so a missing model file fails at start with its path
    t0 = time.monotonic()

    def progress(rec: object) -> None:
        log.info(
            "%s %s run %d: %.1f m%s",
            getattr(rec, "arena", ""),
            getattr(rec, "policy", ""),
            getattr(rec, "run", -1),
            getattr(rec, "safe_flight_m", 0.0),
            " (collision)" if getattr(rec, "collided", False) else "",
        )

    try:
        if args.jobs > 1:
            records, maps = evaluate_parallel(
                spec, args.jobs, factory, progress=lambda line: log.info("%s", line)
            )
        else:
            records, maps = evaluate(spec, backend, progress=progress)
            from gcs.device import cuda_memory, format_cuda_memory

            mem = format_cuda_memory("eval", cuda_memory(args.device))
            if mem:
                log.info("%s", mem)
    except (FileNotFoundError, ValueError) as e:
        log.error("%s", e)
        return 2
    meta = {
        "cap_m": spec.cap_m,
        "runs": spec.runs,
        "seed": spec.seed,
        "mode": spec.mode,
        "depth": spec.depth,
        "arenas": [f"{a}:{d}" for a, d in spec.arenas],
        "policies": spec.policies,
        "wall_s": round(time.monotonic() - t0, 1),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    written = write_outputs(records, maps, out, meta, plots=not args.no_plots)
    log.info("wrote %s", ", ".join(str(p) for p in written.values()))
    log.info("\n%s", (out / "msf.md").read_text())
    return 0
