"""``python -m gcs fly``: fly a vehicle (simulator or drone) closed-loop, depth -> policy -> commands.

Examples::

    python -m gcs fly --takeoff --duration 60 --out runs/fly1     # shipped policy, metric student, reflex
    python -m gcs fly --policy heuristic --mode rc --takeoff
    python -m gcs fly --depth sim-truth --takeoff   # with `python -m sim --publish-depth`

On exit (``--duration``, Ctrl-C, SIGTERM) it lands the vehicle and writes ``flight_summary.json``
and ``flight_path.png`` (when the vehicle reports its pose) into ``--out``.
Depth and policy run on ``--device`` (default ``auto``: the GPU when torch sees one); they are
warmed up on dummy frames before take-off, and a device error in flight holds the vehicle in a
hover with an event (``device_error``), never a crash.
Exit status: 0 flew as asked; 1 the flight failed (no vehicle, take-off failed, warm-up failed,
error); 2 bad configuration (policy or depth model missing, contract mismatch, no such device).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Literal

from gcs.assets import shipped_policy
from gcs.depth import DepthName, DepthOptions, add_depth_args
from gcs.device import DeviceOptions, add_device_arg
from gcs.pilot.reflex import ReflexConfig, add_reflex_args
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args, flag_of
from shared.grid import ActionGrid
from shared.lifecycle import on_stop_signals
from shared.transport import add_zenoh_args

if TYPE_CHECKING:
    from gcs.pilot.loop import PilotConfig
    from shared.grid import RcCalibration

log = logging.getLogger(__name__)

#: The D-PPO policy this repository ships (models/policy/MODEL_CARD.md), flown unless --policy says otherwise.
DEFAULT_POLICY = shipped_policy()


@dataclass(frozen=True)
class FlyConfig:
    """Everything ``gcs fly`` is told, and its command line (one flag per field; Zenoh's apart)."""

    #: A policy file (.pt from export_sb3/save_policy, or a stamped SB3 .zip), or 'heuristic'
    #: (steer to the free-space centre: the baseline).
    policy: str = field(
        default=str(DEFAULT_POLICY),
        metadata={
            "metavar": "PATH|heuristic",
            "help_default": "the shipped D-PPO policy models/policy/dppo.pt",
        },
    )
    #: Command mode: step (one move per decision) or rc (stick commands every --rc-period).
    mode: Literal["step", "rc"] = "step"
    #: rc mode only: the control period (s); refused in step mode, where nothing reads it.
    rc_period: float = field(default=0.5, metadata={"metavar": "S"})
    #: Step mode: horizontal length of one step (m, >= 0.2); a policy trained with another step is
    #: refused, naming its step.
    step_m: float = field(default=ActionGrid().step_m, metadata={"metavar": "M"})
    #: Take off first, once (else wait for the vehicle to fly); a vehicle that lands later (e.g. by
    #: the edge's failsafe while the link was down) is not taken off again: the pilot says it waits
    #: for a take-off.
    takeoff: bool = False
    #: Flight time after take-off (s).
    duration: float | None = field(default=None, metadata={"metavar": "S", "help_default": "until Ctrl-C"})
    #: Write flight_summary.json and flight_path.png here.
    out: Path | None = field(default=None, metadata={"metavar": "DIR", "help_default": "nowhere"})
    #: Land at the first collision.
    end_on_collision: bool = False
    #: Wait this long for the vehicle (s).
    vehicle_wait: float = field(default=30.0, metadata={"metavar": "S"})
    #: Sample actions with this seed instead of flying the most likely.
    sample: int | None = field(default=None, metadata={"metavar": "SEED", "help_default": "the most likely"})
    #: Torch threads for depth and policy.
    threads: int = 1
    #: Policy trunk under bf16 autocast (logits stay fp32).
    bf16: bool = False
    #: Dummy frames through depth and policy before take-off (GPU warm-up).
    warmup_frames: int = 3
    #: The reflex between policy and vehicle (gcs/pilot/reflex.py): a move into what the metric
    #: depth shows nearer than --reflex-guard-m is replaced by the policy's most likely clear one,
    #: and with every move blocked the vehicle turns in place (cw/ccw) until one is clear. Reads
    #: metres: the default student is then the metric one (--no-reflex: the relative one, as before).
    reflex: bool = True
    #: The reflex's settings (its own flags: ``--reflex-guard-m`` ..., ``gcs.pilot.reflex``).
    reflex_options: ReflexConfig = field(default_factory=ReflexConfig)
    #: Depth backend (sim-truth needs `python -m sim --publish-depth` and is for diagnosis only).
    depth: DepthName = "student"
    #: The depth backend's options (``--depth-model`` ...).
    depth_options: DepthOptions = field(default_factory=DepthOptions)
    #: Where depth and policy run (``--device``).
    device_options: DeviceOptions = field(default_factory=DeviceOptions)

    #: Fields only rc mode reads: given in step mode they are refused (they would do nothing).
    RC_ONLY: ClassVar[tuple[str, ...]] = ("rc_period",)

    def pilot_config(self, calib: RcCalibration) -> PilotConfig:
        """What the pilot loop takes of this (its other settings keep their defaults)."""
        from gcs.pilot.loop import PilotConfig

        return PilotConfig(
            mode=self.mode,
            takeoff=self.takeoff,
            duration_s=self.duration,
            out_dir=self.out,
            rc_period_s=self.rc_period,
            rc_calibration=calib,
            end_on_collision=self.end_on_collision,
            vehicle_wait_s=self.vehicle_wait,
            warmup_frames=self.warmup_frames,
        )

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FlyConfig:
        """The config of :func:`add_arguments`' flags (defaults where a flag was not given)."""
        return dataclasses.replace(
            dataclass_from_args(cls, args),
            depth_options=DepthOptions.from_args(args),
            device_options=DeviceOptions.from_args(args),
            reflex_options=ReflexConfig.from_args(args),
        )


def rc_only_given(args: argparse.Namespace) -> list[str]:
    """The rc-only flags given on the command line, with their values (unset flags parse as None)."""
    given = [(name, getattr(args, name, None)) for name in FlyConfig.RC_ONLY]
    return [f"{flag_of(name)} {value}" for name, value in given if value is not None]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_args(parser, FlyConfig)
    add_device_arg(parser)
    add_depth_args(parser)
    add_reflex_args(parser)
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    try:
        fly = FlyConfig.from_args(args)
    except ValueError as e:  # a bad reflex setting, named by its flag
        log.error("%s", e)
        return 2
    rc_only = rc_only_given(args)
    if fly.mode == "step" and rc_only:
        # A new user's `--rc-period 5` in step mode flew as if never given: refused, before any work.
        log.error(
            "%s: only --mode rc reads it (this flight is --mode step); add --mode rc or leave it out",
            ", ".join(rc_only),
        )
        return 2
    os.environ.setdefault("OMP_NUM_THREADS", str(fly.threads))
    import torch

    from gcs.depth import DepthModelError
    from gcs.device import DeviceError
    from gcs.pilot.heuristic import HeuristicPolicy
    from gcs.pilot.loop import Pilot
    from gcs.pilot.pipeline import Actor
    from gcs.pilot.reflex import Reflex, needs_metric
    from gcs.policy.files import (
        ContractMismatchError,
        PolicyFileError,
        contract_diff,
        load_policy,
        make_contract,
    )
    from shared.grid import RcCalibration
    from shared.transport import ZenohOptions, keyspace_from_args, open_session
    from shared.view import DEFAULT_CONTRACT, ViewContractError, check_view_source

    torch.set_num_threads(max(1, fly.threads))
    try:
        fly.depth_options.check(fly.depth)
        try:
            grid = ActionGrid(step_m=fly.step_m)
        except ValueError as e:
            raise ValueError(f"--step-m {fly.step_m}: {e}") from None
    except ValueError as e:
        log.error("%s", e)
        return 2
    try:
        device = fly.device_options.resolve("depth and policy")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    calib = RcCalibration()
    if fly.mode == "rc":
        try:
            for a in range(grid.n_actions):
                grid.rc_command(a, fly.rc_period, calib)
        except ValueError as e:
            log.error("--rc-period %s: %s", fly.rc_period, e)
            return 2
    actor: Actor
    try:
        if fly.policy == "heuristic":
            actor = HeuristicPolicy(grid)
        else:
            policy = load_policy(fly.policy, None, bf16=fly.bf16, channels_last=True, device=device)
            # The pilot makes the view the policy was trained on (its contract's version); the
            # grid, step and motion must be the ones flown here.
            contract = make_contract(
                grid=grid,
                view=policy.view,
                motion=fly.mode,
                rc_period_s=fly.rc_period if fly.mode == "rc" else None,
                rc_calibration=calib,
            )
            diffs = contract_diff(contract, policy.contract)
            if diffs:
                raise ContractMismatchError(policy.path, diffs)
            actor = policy
            # Which file flies, in full: the default depends on where mavnav is installed (gcs/assets.py).
            log.info(
                "policy %s loaded (view contract version %d)", Path(fly.policy).resolve(), policy.view.version
            )
        # The depth backend runs on the device resolved once above, beside the policy.
        extra = {"threads": fly.threads} if fly.depth == "student" else {}
        view = getattr(actor, "view", DEFAULT_CONTRACT)
        # A version-2 policy on the default student: the shipped metric student; so does the reflex.
        depth = fly.depth_options.build(fly.depth, device, metric=view.needs_metric or fly.reflex, **extra)
        # A view the depth cannot make (version 2 on relative depth) is refused here, on the ground.
        check_view_source(view, depth.kind, f"--depth {fly.depth}")
        reflex = None
        if fly.reflex:
            needs_metric(depth, f"--depth {fly.depth}")
            reflex = Reflex(fly.reflex_options, grid)
            log.info("reflex on: %s", reflex.cfg)
    except ContractMismatchError as e:
        # The step is the one difference a flag can make right: say which value the policy needs.
        trained = load_policy(fly.policy, None).contract.get("grid", {}).get("step_m")
        hint = f" (fly it with --step-m {trained})" if trained not in (None, grid.step_m) else ""
        log.error("%s%s", e, hint)
        return 2
    except (FileNotFoundError, DepthModelError, PolicyFileError, ViewContractError, ValueError) as e:
        log.error("%s", e)
        return 2
    if getattr(depth, "diagnosis_only", False):
        log.warning("depth %s is for diagnosis only: never fly a real vehicle with it", depth.name)

    cfg = fly.pilot_config(calib)
    stop = threading.Event()
    keys = keyspace_from_args(args)
    pilot: Pilot | None = None

    def on_signal(name: str) -> None:
        if stop.is_set() and pilot is not None:
            log.warning("%s again: not waiting for the landing to finish", name)
            pilot.abort.set()
            return
        log.info("%s: landing and writing the summary (send it again not to wait for the landing)", name)
        if pilot is not None and not pilot.exit_reason:
            pilot.exit_reason = "signal"
        stop.set()

    restore_signals = on_stop_signals(on_signal)
    try:
        with open_session(ZenohOptions.from_args(args)) as session:
            attach = getattr(depth, "attach", None)
            if callable(attach):
                attach(session, keys.truth_depth())
            pilot = Pilot(session, keys, depth, actor, cfg, grid, stop, reflex)
            if fly.sample is not None:
                import numpy as np

                pilot.pipeline.rng = np.random.default_rng(fly.sample)
            try:
                rc = pilot.run()
                pilot.write_outputs()
            finally:
                pilot.close()
                close = getattr(depth, "close", None)
                if callable(close):
                    close()
        return rc
    finally:
        restore_signals()
