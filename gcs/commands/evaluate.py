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
from dataclasses import replace
from pathlib import Path

from gcs.assets import shipped_policy

log = logging.getLogger(__name__)

#: The shipped policy, flown with the baselines when no --policy is given.
DEFAULT_POLICY = shipped_policy()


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
        help="policy to fly (repeatable; default: the shipped policy models/policy/dppo.pt and the random, "
        "straight and heuristic baselines); all share the start poses",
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
        "--start-yaw-offset",
        type=float,
        default=0.0,
        metavar="DEG",
        help="turn every start pose by DEG (180: each start flown the other way round; default 0)",
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="step limit per run (default: from the cap)"
    )
    parser.add_argument("--mode", choices=["step", "rc"], default="step", help="motion mode (default step)")
    parser.add_argument(
        "--step-m",
        type=float,
        metavar="M",
        help="horizontal length of one step (default: the step the learnt policies were trained with, "
        "all the same, else 0.4); the baselines fly it too",
    )
    parser.add_argument(
        "--frame-size", default="320x240", help="RGB render size for non-sim-truth depth (WxH)"
    )
    parser.add_argument(
        "--jpeg-quality",
        type=int,
        default=85,
        help="JPEG quality of the rendered frame before a non-sim-truth depth backend, as the "
        "simulator's camera stream sends it (default 85; 0 = no JPEG)",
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
    # Evaluation's default input is the simulator's own depth; the pilot's backends are opt-in.
    add_depth_args(parser, default="sim-truth")


def _plot_curves(args: argparse.Namespace, out: Path) -> int:
    """The return curve of each ``--training-log`` run into ``out`` (made here); 2 if one is missing."""
    from gcs.evaluation.report import plot_return_curve

    out.mkdir(parents=True, exist_ok=True)
    for i, run_dir in enumerate(args.training_log or []):
        name = "return_curve.png" if i == 0 else f"return_curve_{i}.png"
        try:
            p = plot_return_curve(Path(run_dir), out / name, window=args.window)
            log.info("return curve: %s", p)
        except FileNotFoundError as e:
            log.error("%s", e)
            return 2
    return 0


def run(args: argparse.Namespace) -> int:
    from gcs.depth import DepthModelError, backend_from_args, check_depth_args
    from gcs.device import DeviceError, cuda_contexts_note, device_from_args
    from gcs.evaluation.report import RunProgress, write_outputs
    from gcs.evaluation.runner import (
        BASELINES,
        EvalSpec,
        RunRecord,
        env_kwargs_for,
        evaluate,
        evaluate_parallel,
        resolve_step_m,
    )
    from gcs.train.envs import probe_env
    from shared.dataclass_cli import parse_wxh

    try:
        w, h = parse_wxh(args.frame_size)
        try:
            env_kwargs = json.loads(args.env_kwargs)
        except ValueError as e:
            raise ValueError(f"--env-kwargs is not JSON ({e}): {args.env_kwargs!r}") from None
        if not isinstance(env_kwargs, dict):
            raise ValueError(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}")
        if not 0 <= args.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality {args.jpeg_quality} is not 0..100")
        if args.runs < 1:
            raise ValueError(f"--runs {args.runs}: need at least one run")
        if not args.cap_m > 0:
            raise ValueError(f"--cap-m {args.cap_m}: the distance cap must be > 0")
        if args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: need at least one process")
        if args.step_m is not None and not args.step_m > 0:
            raise ValueError(f"--step-m {args.step_m}: the step must be > 0 m")
        check_depth_args(args)
    except ValueError as e:
        log.error("%s", e)
        return 2
    out = Path(args.out)
    if args.training_log and not args.policy and not args.arena:
        return _plot_curves(args, out)  # the return curves only
    arenas = [(n, d or args.density) for n, d in map(_arena, args.arena or ["hallway"])]
    spec = EvalSpec(
        arenas=arenas,
        policies=args.policy or [str(DEFAULT_POLICY), *BASELINES],
        runs=args.runs,
        seed=args.seed,
        cap_m=args.cap_m,
        mode=args.mode,
        depth=args.depth,
        frame_size=(w, h),
        jpeg_quality=args.jpeg_quality or None,
        start_yaw_offset_deg=args.start_yaw_offset,
        env_id=args.env_id,
        env_kwargs=env_kwargs,
        max_steps=args.max_steps,
        step_m=args.step_m,
    )
    try:
        # Before any work: the policies' step (or a refusal naming theirs), then one env per
        # arena, so a misspelt arena or env kwarg is one line (with the valid names), not a traceback.
        spec = resolve_step_m(spec)
        for arena, density in spec.arenas:
            probe_env(spec.env_id, env_kwargs_for(spec, arena, density))
    except (ValueError, FileNotFoundError) as e:
        log.error("%s", e)
        return 2
    try:
        device = device_from_args(args, "policies and depth")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    # Resolved once, as a string: worker processes get the same device through the spec and flags.
    args.device = str(device)
    spec = replace(spec, device=args.device)
    backend = None
    factory = None
    if args.depth != "sim-truth":
        # Workers rebuild the backend from the flags (a loaded network does not cross processes);
        # the namespace loses the subcommand's module object, which does not pickle.
        flags = argparse.Namespace(**{k: v for k, v in vars(args).items() if not k.startswith("_")})
        factory = functools.partial(backend_from_args, flags)
        try:
            backend = factory()  # here too, so a missing model file fails at start with its path
        except (DepthModelError, FileNotFoundError, ValueError) as e:
            log.error("%s", e)
            return 2
    rc = _plot_curves(args, out)
    if rc:
        return rc
    note = cuda_contexts_note(args.device, args.jobs, len(spec.arenas) * len(spec.policies))
    if note:
        log.info("%s", note)
    t0 = time.monotonic()

    runs = RunProgress(len(spec.arenas) * len(spec.policies) * spec.runs)

    def progress(rec: RunRecord) -> None:
        log.info("%s", runs.line(rec, " (collision)" if rec.collided else ""))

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
        "step_m": spec.step_m,
        "depth": spec.depth,
        "frame_size": list(spec.frame_size),
        "jpeg_quality": spec.jpeg_quality,
        "start_yaw_offset_deg": spec.start_yaw_offset_deg,
        "arenas": [f"{a}:{d}" for a, d in spec.arenas],
        "policies": spec.policies,
        "wall_s": round(time.monotonic() - t0, 1),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    written = write_outputs(records, maps, out, meta, plots=not args.no_plots)
    log.info("wrote %s", ", ".join(str(p) for p in written.values()))
    log.info("\n%s", (out / "msf.md").read_text())
    return 0
