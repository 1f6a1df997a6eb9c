"""``python -m gcs eval``: Mean Safe Flight over seeded runs, with baselines, a table and plots.

Examples::

    python -m gcs eval --policy models/dppo.pt --policy random --policy straight --policy heuristic \\
        --arena hallway --arena testbed:low --arena warehouse --runs 10 --cap-m 5000 --out runs/eval
    python -m gcs eval --policy runs/dppo-meta/policy.pt --depth student --out runs/eval-student
    python -m gcs eval --training-log runs/dppo-meta --out runs/eval    # the return curve only
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from gcs.assets import shipped_policy
from gcs.depth import DepthOptions, add_depth_args
from gcs.device import DeviceOptions, add_device_arg
from gcs.evaluation.spec import EvalSpec, default_policies
from gcs.pilot.reflex import ReflexConfig, add_reflex_args
from gcs.provenance import git_commit
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args

log = logging.getLogger(__name__)

#: The shipped policy, flown with the baselines when no --policy is given.
DEFAULT_POLICY = shipped_policy()

#: EvalSpec's fields that are not flags: the arenas and policies come from the repeatable
#: --arena and --policy, the device from --device (resolved before it goes into the spec).
_SPEC_NOT_FLAGS = ("arenas", "policies", "device")


@dataclass(frozen=True)
class EvalConfig:
    """Everything ``gcs eval`` is told, and its command line: these fields, :class:`EvalSpec`'s
    (what is flown), the depth options and ``--device``."""

    #: Policy to fly (repeatable); all share the start poses.
    policy: list[str] = field(
        default_factory=list,
        metadata={
            "metavar": "PATH|random|straight|heuristic",
            "help_default": "the shipped policy models/policy/dppo.pt and the random, straight and "
            "heuristic baselines",
        },
    )
    #: Arena (repeatable), with its obstacle density or not, e.g. testbed:low.
    arena: list[str] = field(
        default_factory=list, metadata={"metavar": "NAME[:DENSITY]", "help_default": "hallway"}
    )
    #: Obstacle density when an --arena names none.
    density: str = "medium"
    #: Also plot this run's return curve (repeatable; alone: the return curves only, no flights).
    training_log: list[Path] = field(
        default_factory=list, metadata={"metavar": "RUN_DIR", "help_default": "none"}
    )
    #: Moving-average window of the return curve (episodes).
    window: int = 100
    #: Write the plots (--no-plots: JSON and table only).
    plots: bool = True
    #: Processes flying (arena, policy) cells side by side; same records as 1.
    jobs: int = 1
    #: Output directory (JSON, table, plots); required.
    out: Path | None = field(default=None, metadata={"metavar": "DIR", "help_default": "none: required"})
    #: What is flown (arenas and policies from the fields above).
    spec: EvalSpec = field(default_factory=EvalSpec)
    #: The depth backend's options (``--depth-model`` ...); the backend is ``spec.depth``.
    depth_options: DepthOptions = field(default_factory=DepthOptions)
    #: Where policies and depth run (``--device``; ``spec.device`` is its resolved form).
    device_options: DeviceOptions = field(default_factory=DeviceOptions)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> EvalConfig:
        """The config of :func:`add_arguments`' flags (defaults where a flag was not given)."""
        cfg = dataclass_from_args(cls, args)
        # EvalSpec.device is skipped as a flag, but its name is --device's: keep it off the spec
        # until run() resolves --device.
        spec = replace(dataclass_from_args(EvalSpec, args), device=EvalSpec().device)
        arenas = [_arena(a, cfg.density) for a in cfg.arena or ["hallway"]]
        spec = replace(
            spec,
            arenas=arenas,
            policies=list(cfg.policy) or default_policies(),
            reflex_options=ReflexConfig.from_args(args),
        )
        return replace(
            cfg,
            spec=spec,
            depth_options=DepthOptions.from_args(args),
            device_options=DeviceOptions.from_args(args),
        )

    def check(self) -> None:
        """Refuse (ValueError, one line naming the flag) what would fail or mean nothing later."""
        spec = self.spec
        if spec.jpeg_quality is not None and not 0 <= spec.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality {spec.jpeg_quality} is not 0..100")
        if spec.runs < 1:
            raise ValueError(f"--runs {spec.runs}: need at least one run")
        if not spec.cap_m > 0:
            raise ValueError(f"--cap-m {spec.cap_m}: the distance cap must be > 0")
        if self.jobs < 1:
            raise ValueError(f"--jobs {self.jobs}: need at least one process")
        if spec.step_m is not None and not spec.step_m > 0:
            raise ValueError(f"--step-m {spec.step_m}: the step must be > 0 m")
        if self.out is None:
            raise ValueError("--out DIR is required: where the results go")
        self.depth_options.check(spec.depth)


def _arena(text: str, density: str) -> tuple[str, str]:
    name, _, given = text.partition(":")
    return name, given or density


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_args(parser, EvalConfig)  # its list fields are repeatable flags
    add_dataclass_args(parser, EvalSpec, skip=_SPEC_NOT_FLAGS)
    add_device_arg(parser)
    add_depth_args(parser)
    add_reflex_args(parser)


def _plot_curves(cfg: EvalConfig, out: Path) -> int:
    """The return curve of each ``--training-log`` run into ``out`` (made here); 2 if one is missing."""
    from gcs.evaluation.report import plot_return_curve

    out.mkdir(parents=True, exist_ok=True)
    for i, run_dir in enumerate(cfg.training_log):
        name = "return_curve.png" if i == 0 else f"return_curve_{i}.png"
        try:
            p = plot_return_curve(Path(run_dir), out / name, window=cfg.window)
            log.info("return curve: %s", p)
        except FileNotFoundError as e:
            log.error("%s", e)
            return 2
    return 0


def run(args: argparse.Namespace) -> int:
    from gcs.depth import DepthModelError
    from gcs.device import DeviceError, cuda_contexts_note
    from gcs.evaluation.report import RunProgress, write_outputs
    from gcs.evaluation.runner import (
        RunRecord,
        env_kwargs_for,
        evaluate,
        evaluate_parallel,
        needs_metric_depth,
        resolve_policies,
    )
    from gcs.pilot.reflex import needs_metric
    from gcs.train.envs import probe_env

    try:
        cfg = EvalConfig.from_args(args)
        cfg.check()
    except ValueError as e:
        log.error("%s", e)
        return 2
    assert cfg.out is not None  # check() refused None
    out = cfg.out
    if cfg.training_log and not cfg.policy and not cfg.arena:
        return _plot_curves(cfg, out)  # the return curves only
    spec = cfg.spec
    try:
        # Before any work: the policies' step and view version (or a refusal naming theirs), then
        # one env per arena, so a misspelt arena or env kwarg is one line (with the valid names),
        # not a traceback.
        spec = resolve_policies(spec)
        for arena, density in spec.arenas:
            probe_env(spec.env_id, env_kwargs_for(spec, arena, density))
    except (ValueError, FileNotFoundError) as e:
        log.error("%s", e)
        return 2
    try:
        device = cfg.device_options.resolve("policies and depth")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    # Resolved once, as a string: worker processes get the same device through the spec.
    spec = replace(spec, device=str(device))
    backend = None
    factory = None
    if spec.depth != "sim-truth":
        # Workers rebuild the backend from the options (a loaded network does not cross processes).
        # A version-2 view needs metric depth: the default student is then the metric one.
        # So does the reflex, which reads metres.
        factory = functools.partial(
            cfg.depth_options.build, spec.depth, spec.device, metric=needs_metric_depth(spec) or spec.reflex
        )
        try:
            backend = factory()  # here too, so a missing model file fails at start with its path
            if spec.reflex:
                needs_metric(backend, f"--depth {spec.depth}")
        except (DepthModelError, FileNotFoundError, ValueError) as e:
            log.error("%s", e)
            return 2
    rc = _plot_curves(cfg, out)
    if rc:
        return rc
    note = cuda_contexts_note(spec.device, cfg.jobs, len(spec.arenas) * len(spec.policies))
    if note:
        log.info("%s", note)
    t0 = time.monotonic()
    code = git_commit()  # now: the tree may move on while a long evaluation runs

    runs = RunProgress(len(spec.arenas) * len(spec.policies) * spec.runs)

    def progress(rec: RunRecord) -> None:
        log.info("%s", runs.line(rec, " (collision)" if rec.collided else ""))

    try:
        if cfg.jobs > 1:
            records, maps = evaluate_parallel(
                spec, cfg.jobs, factory, progress=lambda line: log.info("%s", line)
            )
        else:
            records, maps = evaluate(spec, backend, progress=progress)
            from gcs.device import cuda_memory, format_cuda_memory

            mem = format_cuda_memory("eval", cuda_memory(spec.device))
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
        "reflex": dataclasses.asdict(spec.reflex_options) if spec.reflex else None,
        "arenas": [f"{a}:{d}" for a, d in spec.arenas],
        "policies": spec.policies,
        "wall_s": round(time.monotonic() - t0, 1),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        # The code it ran: a run is replayed decision for decision only at the same commit.
        "code": code,
    }
    written = write_outputs(records, maps, out, meta, plots=cfg.plots)
    log.info("wrote %s", ", ".join(str(p) for p in written.values()))
    log.info("\n%s", (out / "msf.md").read_text())
    return 0
