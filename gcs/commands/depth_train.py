"""``python -m gcs depth-train``: train the embedded student on simulator RGB / metric-depth pairs.

Collects frames from the ``meta`` arenas (random layouts, tints and lights), trains the student
with the scale-and-shift-invariant loss (``--loss metric``: plus a log-depth term that teaches
the scale, for a student whose output is inverse depth in 1/m), evaluates it on the held-out
arenas (hallway, testbed, warehouse, and unseen meta layouts) against a constant-prior
baseline, fits the simulator's estimator-error model from the student's errors, and writes the
weights, the error model, a JSON report and the model card. ``--errors-only`` trains nothing: it
fits and writes the error model of the student already at ``--out``, on the same held-out frames.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable

    import torch

    from gcs.depth.base import DepthOutput
    from gcs.depth.data import FrameSet

from gcs.assets import shipped_metric_student, shipped_policy, shipped_student
from gcs.depth.metrics import NEAR_M
from gcs.depth.onpolicy import PILOT_SEED
from gcs.device import add_device_arg

log = logging.getLogger(__name__)

#: Where the files it writes go by default: beside the shipped student, which they replace.
STUDENT_DIR = shipped_student().parent
HELD_OUT = ("hallway", "testbed", "warehouse")
#: The training frames' domain randomisation (and the pilot frames' that go with them).
RANDOMISATION: dict[str, object] = {"appearance": True, "lighting": True}
#: The files written, by flag: (relative student's, metric student's) names in STUDENT_DIR. A
#: metric run writes beside the shipped student, never over it.
OUTPUTS = {
    "--out": ("student.safetensors", "metric.safetensors"),
    "--card": ("MODEL_CARD.md", "METRIC_MODEL_CARD.md"),
    "--error-model": ("error_model.json", "metric_error_model.json"),
    "--report": ("train_report.json", "metric_train_report.json"),
}


def _default_outputs(args: argparse.Namespace) -> None:
    """Fill the output paths left unset, by ``--loss`` (:data:`OUTPUTS`): in ``--out``'s folder
    when it is given (a trial run written elsewhere must never replace the shipped student's card,
    error model or report), else in STUDENT_DIR."""
    folder = STUDENT_DIR if args.out is None else Path(args.out).parent
    for flag, names in OUTPUTS.items():
        dest = flag[2:].replace("-", "_")
        if getattr(args, dest) is None:
            setattr(args, dest, folder / names[args.loss == "metric"])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--frames", type=int, default=6000, help="training frames from meta arenas (default: 6000)"
    )
    parser.add_argument(
        "--eval-frames", type=int, default=300, help="frames per held-out arena (default: 300)"
    )
    parser.add_argument("--steps", type=int, default=4000, help="optimiser steps (default: 4000)")
    parser.add_argument("--batch", type=int, default=32, help="frames per step (default: 32)")
    parser.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (default: 2e-3)")
    parser.add_argument(
        "--train-budget-s", type=float, default=780.0, help="stop training after this (default: 780 s)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default: 1: on a shared 2-core box 2 threads ran 8x slower)",
    )
    parser.add_argument(
        "--loss",
        choices=("ssi", "metric"),
        default="ssi",
        help="ssi: relative depth (scale and shift free); metric: inverse depth in 1/m, which version 2 "
        "of the view contract needs (default: ssi)",
    )
    parser.add_argument(
        "--metric-weight",
        type=float,
        default=1.0,
        help="--loss metric: weight of the log-depth (scale) term (default: 1.0)",
    )
    parser.add_argument(
        "--read-far-weight",
        type=float,
        default=0.0,
        help=f"--loss metric: extra weight on reading a pixel nearer than {NEAR_M:g} m too far (one-sided: "
        "reading it too near costs nothing extra) (default: 0.0)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for data, init and batches (default: 0)")
    parser.add_argument(
        "--init",
        type=Path,
        help="start from this student file's weights (fine-tuning; the same output kind as --loss) "
        "instead of a fresh network",
    )
    parser.add_argument(
        "--pilot-frames",
        type=int,
        default=0,
        help="--loss metric: also train on this many frames from the pilot's own flights (the shipped "
        "policy and reflex on --init's estimates, or the shipped metric student's; gcs.depth.onpolicy) "
        "(default: 0)",
    )
    parser.add_argument(
        "--pilot-seed",
        type=int,
        default=PILOT_SEED,
        help=f"first meta layout the pilot flies (default: {PILOT_SEED}: clear of the reflex's tuning "
        "and validation layouts)",
    )
    parser.add_argument(
        "--layout-every", type=int, default=2, help="new meta layout every N episodes (default: 2)"
    )
    parser.add_argument(
        "--render", default="320x240", help="simulator render size WxH (default: 320x240, the stream's)"
    )
    for flag, what in (
        ("--out", "weights"),
        ("--card", "model card"),
        ("--error-model", "estimator-error model"),
        ("--report", "JSON report"),
    ):
        rel, met = OUTPUTS[flag]
        parser.add_argument(
            flag,
            type=Path,
            default=None,
            help=f"{what} to write (default: {STUDENT_DIR / rel}; --loss metric: {STUDENT_DIR / met})"
            + ("" if flag == "--out" else "; with --out, the same name in --out's folder"),
        )
    parser.add_argument(
        "--errors-only",
        action="store_true",
        help="no training: fit the estimator-error model (--error-model) of the student already at "
        "--out on the held-out frames, and update its --report and --card where they exist",
    )
    parser.add_argument("--cache", type=Path, help="directory to keep/reuse collected frames (.npz)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_device_arg(parser)


def _render_wh(args: argparse.Namespace) -> tuple[int, int]:
    """``--render WxH`` as (width, height)."""
    w, h = (int(v) for v in args.render.lower().split("x"))
    return w, h


def cached_frames(
    cache_dir: Path | None,
    name: str,
    desc: str,
    total: int,
    collect: Callable[[Callable[[int], None]], FrameSet],
    progress: bool = True,
) -> tuple[FrameSet, bool]:
    """Frames from ``cache_dir``'s file ``name`` when it is there, else ``collect(tick)`` with a
    progress bar, saved there; and whether they came from the cache."""
    from tqdm import tqdm

    from gcs.depth.data import FrameSet
    from shared.lifecycle import on_stop_signals

    cache = None if cache_dir is None else cache_dir / name
    if cache is not None and cache.is_file():
        log.info("reusing %s", cache)
        return FrameSet.load(str(cache)), True
    # Ctrl-C while collecting: the handler only sets a flag, and the next frame raises from plain
    # code. Relying on the default handler's KeyboardInterrupt, a fresh-clone CI run under load
    # once lost the first Ctrl-C here (the collection went on for 30 s; the cause was not found).
    asked: list[str] = []
    restore = on_stop_signals(asked.append)

    def tick(n: int) -> None:
        bar.update(n)
        if asked:
            raise KeyboardInterrupt(asked[0])

    try:
        with tqdm(total=total, desc=desc, unit="frame", disable=not progress) as bar:
            fs = collect(tick)
    finally:
        restore()
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        fs.save(str(cache))
    return fs, False


def collect_frames(
    arena: str,
    frames: int,
    seed: int,
    env_kwargs: dict[str, object],
    *,
    cache_dir: Path | None,
    render_wh: tuple[int, int] = (320, 240),
    progress: bool = True,
) -> tuple[FrameSet, bool]:
    """``frames`` random-move frames of ``arena`` (``gcs.depth.data.collect_sim``), through
    :func:`cached_frames`: (frames, whether they came from the cache)."""
    from gcs.depth.data import collect_sim

    w, h = render_wh
    return cached_frames(
        cache_dir,
        f"{arena}-{frames}-{seed}-{w}x{h}.npz",
        f"frames {arena}",
        frames,
        lambda tick: collect_sim(arena, frames, seed, render_wh=(w, h), env_kwargs=env_kwargs, progress=tick),
        progress,
    )


def _collect(
    arena: str, frames: int, seed: int, args: argparse.Namespace, env_kwargs: dict[str, object]
) -> tuple[FrameSet, bool]:
    """(frames, whether they came from the cache)."""
    return collect_frames(
        arena,
        frames,
        seed,
        env_kwargs,
        cache_dir=args.cache,
        render_wh=_render_wh(args),
        progress=not args.no_progress,
    )


def _file_tag(path: Path) -> str:
    """A short content hash: a cache of frames flown with one student or policy is never reused
    with another."""
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()[:10]


def _collect_pilot(args: argparse.Namespace, train_kw: dict[str, object]) -> tuple[FrameSet, bool]:
    """--pilot-frames: frames from the pilot's own flights (gcs.depth.onpolicy), and whether they
    came from the cache."""
    from gcs.depth.onpolicy import collect_pilot

    student, policy = args.init or shipped_metric_student(), shipped_policy()
    w, h = _render_wh(args)
    name = f"pilot-{args.pilot_frames}-{args.pilot_seed}-{_file_tag(student)}-{_file_tag(policy)}-{w}x{h}.npz"
    log.info("pilot frames: %s flying on %s", policy, student)
    # The training frames' appearance and lights, in layouts with corridors (as the pilot is tuned).
    env_kwargs = {"randomisation": train_kw["randomisation"], "meta": {"corridor_p": 0.4}}
    return cached_frames(
        args.cache,
        name,
        "frames pilot",
        args.pilot_frames,
        lambda tick: collect_pilot(
            args.pilot_frames,
            args.pilot_seed,
            policy=policy,
            student=student,
            env_kwargs=env_kwargs,
            render_wh=(w, h),
            progress=tick,
        ),
        not args.no_progress,
    )


def meta_output(metric: bool) -> DepthOutput:
    """The student file's (and its error model's) ``output``: what a metric or relative loss makes."""
    return "metric" if metric else "inverse"


#: The held-out frame sets, in the order their seeds come from (set ``k``: seed ``10_000 + k``).
HELD_OUT_SETS = (*HELD_OUT, "meta")


def held_out_frames(
    frames: int,
    *,
    cache_dir: Path | None,
    render_wh: tuple[int, int] = (320, 240),
    progress: bool = True,
    arenas: tuple[str, ...] = HELD_OUT_SETS,
) -> tuple[dict[str, FrameSet], bool]:
    """The held-out frames of ``arenas`` (and whether every set came from the cache): the arenas
    of HELD_OUT and unseen meta layouts, each with its fixed seed, so every run scores the same
    frames."""
    evals: dict[str, FrameSet] = {}
    cached = True
    for arena in arenas:
        k = HELD_OUT_SETS.index(arena)
        # Unseen meta layouts: another seed range than training's.
        kw: dict[str, object] = {"seed": 10_000 + k} if arena == "meta" else {"seed": k}
        fs, hit = collect_frames(
            arena, frames, 10_000 + k, kw, cache_dir=cache_dir, render_wh=render_wh, progress=progress
        )
        cached = cached and hit
        evals["meta (unseen layouts)" if arena == "meta" else arena] = fs
    return evals, cached


def _held_out(args: argparse.Namespace) -> tuple[dict[str, FrameSet], bool]:
    """:func:`held_out_frames` at ``--eval-frames``, from ``--cache``."""
    return held_out_frames(
        args.eval_frames, cache_dir=args.cache, render_wh=_render_wh(args), progress=not args.no_progress
    )


def _fit_errors_only(args: argparse.Namespace, device: torch.device) -> int:
    """--errors-only: the error model of the student at --out, fitted as a training run fits it."""
    import json

    import numpy as np

    from gcs.depth.base import DepthModelError
    from gcs.depth.card import write_card
    from gcs.depth.error_model import fit_error_model
    from gcs.depth.student import load_student
    from gcs.depth.train import predict

    try:
        net, meta = load_student(args.out)
    except DepthModelError as e:
        log.error("%s", e)
        return 2
    if (meta.output == "metric") != (args.loss == "metric"):
        log.error(
            "%s is a %s student; --loss %s fits the other kind (use --loss %s)",
            args.out,
            "metric" if meta.output == "metric" else "relative",
            args.loss,
            "metric" if meta.output == "metric" else "ssi",
        )
        return 2
    evals, _ = _held_out(args)
    held = [evals[a] for a in HELD_OUT]
    preds = np.concatenate([predict(net, fs.rgb, device=device) for fs in held])
    depth = np.concatenate([fs.depth for fs in held])
    em = fit_error_model(preds, depth, seed=args.seed, output=meta.output)
    args.error_model.parent.mkdir(parents=True, exist_ok=True)
    fit = em.save(args.error_model, source=f"student {args.out.name}, held-out {', '.join(HELD_OUT)}")
    log.info("wrote %s and %s (the error model of %s)", args.error_model, fit, args.out)
    if args.report.is_file():
        # The student's report and card say which error model goes with it: both follow the refit.
        report = json.loads(args.report.read_text())
        report["error_model"] = em.to_json("student")
        args.report.write_text(json.dumps(report, indent=2) + "\n")
        write_card(args.card, report)
        log.info("updated the error model in %s and %s", args.report, args.card)
    return 0


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np
    import torch

    from gcs.depth.card import machine, write_card
    from gcs.depth.data import FrameSet
    from gcs.depth.error_model import fit_error_model
    from gcs.depth.metrics import near_read_far
    from gcs.depth.student import StudentBackend, StudentMeta, StudentNet, save_student
    from gcs.depth.train import TrainConfig, constant_prior, evaluate, predict, span_min_for, train_student
    from gcs.device import DeviceError, device_from_args
    from shared.view import METRIC_SPAN_MIN

    _default_outputs(args)
    torch.set_num_threads(args.threads)
    try:
        device = device_from_args(args, "student training")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    t_start = time.monotonic()
    if args.errors_only:
        return _fit_errors_only(args, device)
    metric = args.loss == "metric"
    if args.pilot_frames < 0:
        log.error("--pilot-frames must be >= 0, got %d", args.pilot_frames)
        return 2
    if args.read_far_weight < 0:
        log.error("--read-far-weight must be >= 0, got %g", args.read_far_weight)
        return 2
    if args.read_far_weight and not metric:
        log.error("--read-far-weight needs --loss metric: a relative student has no true scale to read far")
        return 2
    if args.pilot_frames and not metric:
        log.error("--pilot-frames needs --loss metric: the pilot's reflex reads metric depth")
        return 2
    start: StudentNet | None = None
    if args.init is not None:
        from gcs.depth.base import DepthModelError
        from gcs.depth.student import load_student

        try:
            start, init_meta = load_student(args.init)
        except DepthModelError as e:
            log.error("--init: %s", e)
            return 2
        if (init_meta.output == "metric") != metric:
            kind = "metric" if init_meta.output == "metric" else "relative"
            log.error(
                "--init %s is a %s student; --loss %s trains the other kind", args.init, kind, args.loss
            )
            return 2
    # --- data
    train_kw: dict[str, object] = {
        "randomisation": RANDOMISATION,
        "layout_every": args.layout_every,
        "seed": args.seed,
    }
    train, cached = _collect("meta", args.frames, args.seed, args, train_kw)
    n_random = len(train)
    if args.pilot_frames:
        pilot, pilot_cached = _collect_pilot(args, train_kw)
        train = FrameSet.concat([train, pilot])
        cached = cached and pilot_cached
    evals, held_cached = _held_out(args)
    cached = cached and held_cached
    t_data = time.monotonic()
    log.info(
        "collected %d training and %d held-out frames in %.0f s",
        len(train),
        sum(map(len, evals.values())),
        t_data - t_start,
    )

    # --- training
    tc = TrainConfig(
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        time_budget_s=args.train_budget_s,
        seed=args.seed,
        loss=args.loss,
        metric_weight=args.metric_weight,
        read_far_weight=args.read_far_weight,
    )
    net, history = train_student(
        train.rgb,
        train.inv,
        train.mask,
        tc,
        start or StudentNet(),
        progress=not args.no_progress,
        device=device,
    )
    t_train = time.monotonic()

    # --- evaluation against the constant prior
    prior = constant_prior(train.inv, train.mask)
    results: dict[str, dict[str, Any]] = {}
    held_preds, held_depth = [], []
    for name, fs in evals.items():
        preds = predict(net, fs.rgb, device=device)
        s = evaluate(preds, fs.depth)
        b = evaluate(np.repeat(prior[None], len(fs), axis=0), fs.depth)
        results[name] = {"student": vars(s), "prior": vars(b)}
        if metric:
            # Scored as it is too: the scale is what a metric student is for; and how often it
            # reads what is near far, which the reflex cannot survive.
            results[name]["student_unaligned"] = vars(evaluate(preds, fs.depth, align=False))
            results[name]["near_read_far"] = near_read_far(preds, fs.depth)
        log.info(
            "%-22s student AbsRel %.3f d1 %.3f | prior AbsRel %.3f d1 %.3f%s",
            name,
            s.abs_rel,
            s.delta1,
            b.abs_rel,
            b.delta1,
            f" | unaligned AbsRel {results[name]['student_unaligned']['abs_rel']:.3f}" if metric else "",
        )
        if name in HELD_OUT:
            held_preds.append(preds)
            held_depth.append(fs.depth)
    sub = slice(0, min(len(train), 600))
    # A metric student's output is in 1/m already: the view's metric span applies as it is.
    span_min = (
        METRIC_SPAN_MIN
        if metric
        else span_min_for(predict(net, train.rgb[sub], device=device), train.depth[sub], METRIC_SPAN_MIN)
    )
    em = fit_error_model(
        np.concatenate(held_preds), np.concatenate(held_depth), seed=args.seed, output=meta_output(metric)
    )
    t_eval = time.monotonic()

    # --- save
    command = "python -m gcs depth-train " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    provenance = {
        "trained_on": "simulator meta arenas only",
        "command": command,
        "train_steps": len(history),
        "final_loss": float(np.mean([h["loss"] for h in history[-50:]])),
        "eval": results,
    }
    meta = StudentMeta(
        config=net.config, span_min=span_min, provenance=provenance, output=meta_output(metric)
    )
    save_student(args.out, net, meta)
    args.error_model.parent.mkdir(parents=True, exist_ok=True)
    em.save(args.error_model, source=f"student {args.out.name}, held-out {', '.join(HELD_OUT)}")

    # Latency as the pilot will see it (a 320x240 frame, preprocessing included).
    backend = StudentBackend(args.out, device=device)
    frame = np.ascontiguousarray(np.repeat(np.repeat(evals["hallway"].rgb[0], 2, 0), 2, 1)[:240, :320])
    frame = np.ascontiguousarray(
        np.pad(frame, ((0, max(0, 240 - frame.shape[0])), (0, max(0, 320 - frame.shape[1])), (0, 0)))
    )
    times = []
    for i in range(120):
        t0 = time.perf_counter()
        backend.estimate(frame)
        if i >= 20:
            times.append(1e3 * (time.perf_counter() - t0))
    report = {
        "command": command,
        "machine": machine(),
        "threads": args.threads,
        "device": str(device),
        "params": int(sum(p.numel() for p in net.parameters())),
        "file_kb": args.out.stat().st_size / 1024,
        "input_hw": list(net.config.input_hw),
        "span_min": span_min,
        "output": meta.output,
        "out": args.out.name,
        "latency_ms": {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99))},
        "data": {
            "train_frames": len(train),
            "random_frames": n_random,
            "pilot_frames": len(train) - n_random,
            "pilot_seed": args.pilot_seed if args.pilot_frames else None,
            "init": str(args.init) if args.init is not None else None,
            "eval_frames": args.eval_frames,
            "layout_every": args.layout_every,
            "render_wh": list(_render_wh(args)),
            "cached": "collected by an earlier run" if cached else "",
        },
        "train": tc.to_dict(),
        "train_steps": len(history),
        "loss_first_last": [history[0]["loss"], provenance["final_loss"]],
        "eval": results,
        "error_model": em.to_json("student"),
        "wall_s": {
            "data": t_data - t_start,
            "train": t_train - t_data,
            "eval": t_eval - t_train,
            "total": time.monotonic() - t_start,
        },
    }
    args.report.write_text(json.dumps(report, indent=2) + "\n")
    write_card(args.card, report)
    log.info("wrote %s, %s, %s and %s", args.out, args.error_model, args.report, args.card)
    return 0
