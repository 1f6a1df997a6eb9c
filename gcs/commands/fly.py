"""``python -m gcs fly``: fly a vehicle (simulator or drone) closed-loop, depth -> policy -> commands.

Examples::

    python -m gcs fly --takeoff --duration 60 --out runs/fly1     # shipped policy, student depth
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
import logging
import os
import threading
from pathlib import Path

from gcs.assets import shipped_policy
from gcs.device import add_device_arg
from shared.grid import ActionGrid
from shared.lifecycle import on_stop_signals
from shared.transport import add_zenoh_args

log = logging.getLogger(__name__)

#: The D-PPO policy this repository ships (models/policy/MODEL_CARD.md), flown unless --policy says otherwise.
DEFAULT_POLICY = shipped_policy()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from gcs.depth import add_depth_args

    parser.add_argument(
        "--policy",
        default=str(DEFAULT_POLICY),
        metavar="PATH|heuristic",
        help="a policy file (.pt from export_sb3/save_policy, or a stamped SB3 .zip), or 'heuristic' "
        "(steer to the free-space centre: the baseline); default: the shipped D-PPO policy "
        "models/policy/dppo.pt",
    )
    parser.add_argument("--mode", choices=["step", "rc"], default="step", help="command mode (default: step)")
    parser.add_argument(
        "--rc-period", type=float, default=0.5, metavar="S", help="rc mode control period (s)"
    )
    parser.add_argument(
        "--step-m",
        type=float,
        default=ActionGrid().step_m,
        metavar="M",
        help=f"step mode: horizontal length of one step (m, >= 0.2; default {ActionGrid().step_m}); "
        "a policy trained with another step is refused, naming its step",
    )
    parser.add_argument(
        "--takeoff",
        action="store_true",
        help="take off first, once (else wait for the vehicle to fly); a vehicle that lands later "
        "(e.g. by the edge's failsafe while the link was down) is not taken off again: the pilot "
        "says it waits for a take-off",
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="flight time after take-off (s); default: until Ctrl-C"
    )
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="write flight_summary.json and flight_path.png here"
    )
    parser.add_argument("--end-on-collision", action="store_true", help="land at the first collision")
    parser.add_argument(
        "--vehicle-wait", type=float, default=30.0, metavar="S", help="wait this long for the vehicle"
    )
    parser.add_argument(
        "--sample", type=int, metavar="SEED", help="sample actions (seeded) instead of the most likely"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads for depth and policy (default 1)"
    )
    parser.add_argument(
        "--bf16", action="store_true", help="policy trunk under bf16 autocast (logits stay fp32)"
    )
    parser.add_argument(
        "--warmup-frames",
        type=int,
        default=3,
        metavar="N",
        help="dummy frames through depth and policy before take-off (GPU warm-up; default 3)",
    )
    add_device_arg(parser)
    add_depth_args(parser)
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from gcs.depth import DepthModelError, backend_from_args, check_depth_args
    from gcs.device import DeviceError, device_from_args
    from gcs.pilot.heuristic import HeuristicPolicy
    from gcs.pilot.loop import Pilot, PilotConfig
    from gcs.pilot.pipeline import Actor
    from gcs.policy.files import ContractMismatchError, PolicyFileError, load_policy, make_contract
    from shared.grid import RcCalibration
    from shared.transport import ZenohOptions, keyspace_from_args, open_session

    torch.set_num_threads(max(1, args.threads))
    try:
        check_depth_args(args)
        try:
            grid = ActionGrid(step_m=args.step_m)
        except ValueError as e:
            raise ValueError(f"--step-m {args.step_m}: {e}") from None
    except ValueError as e:
        log.error("%s", e)
        return 2
    try:
        device = device_from_args(args, "depth and policy")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    args.device = str(device)  # resolved once: the depth backend gets the same device
    calib = RcCalibration()
    if args.mode == "rc":
        try:
            for a in range(grid.n_actions):
                grid.rc_command(a, args.rc_period, calib)
        except ValueError as e:
            log.error("--rc-period %s: %s", args.rc_period, e)
            return 2
    actor: Actor
    try:
        if args.policy == "heuristic":
            actor = HeuristicPolicy(grid)
        else:
            contract = make_contract(
                grid=grid,
                motion=args.mode,
                rc_period_s=args.rc_period if args.mode == "rc" else None,
                rc_calibration=calib,
            )
            actor = load_policy(args.policy, contract, bf16=args.bf16, channels_last=True, device=device)
            # Which file flies, in full: the default depends on where mavnav is installed (gcs/assets.py).
            log.info("policy %s loaded", Path(args.policy).resolve())
        depth = backend_from_args(args, **({"threads": args.threads} if args.depth == "student" else {}))
    except ContractMismatchError as e:
        # The step is the one difference a flag can make right: say which value the policy needs.
        trained = load_policy(args.policy, None).contract.get("grid", {}).get("step_m")
        hint = f" (fly it with --step-m {trained})" if trained not in (None, grid.step_m) else ""
        log.error("%s%s", e, hint)
        return 2
    except (FileNotFoundError, DepthModelError, PolicyFileError) as e:
        log.error("%s", e)
        return 2
    if getattr(depth, "diagnosis_only", False):
        log.warning("depth %s is for diagnosis only: never fly a real vehicle with it", depth.name)

    cfg = PilotConfig(
        mode=args.mode,
        takeoff=args.takeoff,
        duration_s=args.duration,
        out_dir=args.out,
        rc_period_s=args.rc_period,
        rc_calibration=calib,
        end_on_collision=args.end_on_collision,
        vehicle_wait_s=args.vehicle_wait,
        warmup_frames=args.warmup_frames,
    )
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
            pilot = Pilot(session, keys, depth, actor, cfg, grid, stop)
            if args.sample is not None:
                import numpy as np

                pilot.pipeline.rng = np.random.default_rng(args.sample)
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
