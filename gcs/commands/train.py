"""``python -m gcs train``: PPO on the paper's network over local or remote simulator workers.

Examples::

    python -m gcs train --config configs/train/meta.yaml --out runs/dppo-meta
    python -m gcs train --config configs/train/meta.yaml --out runs/dppo-meta --resume
    python -m sim worker --pool lab &  python -m sim worker --pool lab &
    python -m gcs train --remote-workers 2 --pool lab --out runs/remote
    python -m gcs train --init models/dppo.pt --train-layers last2 --out runs/finetune
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from gcs.device import add_device_arg  # light: no torch until called
from gcs.train.config import TrainConfig  # light: a dataclass, no torch
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args, parse_set
from shared.lifecycle import interrupt_on_signals
from shared.transport import add_zenoh_args

log = logging.getLogger(__name__)


#: Flags of ``gcs train`` that set a key of ``TrainConfig.env_kwargs`` (not fields themselves).
ENV_KWARG_FLAGS = ("arena", "density", "mode")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="training config (YAML or JSON; flags override it)")
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="run directory (checkpoints, tb/, episodes.csv); default runs/{env}__{exp}__{seed}__{time}",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its latest checkpoint"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any config field, typed as the field (JSON or plain text), e.g. --set bf16=false "
        '--set \'env_kwargs={"arena": "hallway", "step_m": 0.5}\'; the flags below override it',
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    # The config's fields, one flag each; their defaults are TrainConfig's (a --config file's
    # value, or --set's, wins over those, and a flag given wins over both).
    cfg = parser.add_argument_group(
        "training config (TrainConfig's fields, also --config and --set keys; a default shown is "
        "the class's: a --config file or --set changes it, a flag given wins over both)"
    )
    add_dataclass_args(cfg, TrainConfig)
    env = parser.add_argument_group("env kwargs (each sets one key of env_kwargs)")
    env.add_argument("--arena", help="env arena (sets env_kwargs.arena)")
    env.add_argument("--density", help="env obstacle density (sets env_kwargs.density)")
    env.add_argument("--mode", choices=["step", "rc"], help="motion mode (sets env_kwargs.mode)")
    # Not a config field: the device is the machine's, so a GPU run can resume on a CPU.
    add_device_arg(parser)
    add_zenoh_args(parser)


def build_config(args: argparse.Namespace) -> TrainConfig:
    saved = Path(args.out or ".") / "config.json"
    if args.config:
        cfg = TrainConfig.from_file(args.config)
    elif args.resume and saved.is_file():
        # Resuming without --config continues the run's own settings (its budget included).
        cfg = TrainConfig.from_file(saved)
    else:
        cfg = TrainConfig()
    for item in args.set:
        # Typed per field: --set bf16=maybe is refused here (it used to train anyway).
        key, value = parse_set(TrainConfig, item, "training config")
        cfg = TrainConfig.from_dict({**cfg.to_dict(), key: value})
    cfg = dataclass_from_args(TrainConfig, args, base=cfg)
    env_kwargs = dict(cfg.env_kwargs)
    for name in ENV_KWARG_FLAGS:
        v = getattr(args, name, None)
        if v is not None:
            env_kwargs[name] = v
    return cfg.replace(env_kwargs=env_kwargs)


def run(args: argparse.Namespace) -> int:
    from gcs.device import DeviceError, device_from_args
    from gcs.train.remote import WorkerError, WorkerLostError
    from gcs.train.trainer import EnvConfigError, TrainError, train
    from shared.transport import ZenohOptions

    try:
        cfg = build_config(args)
    except (ValueError, FileNotFoundError, TypeError) as e:
        log.error("bad training configuration: %s", e)
        return 2
    if cfg.remote_workers == 0 and not args.resume:
        # One env here before anything else: a bad arena or kwarg is one line, not a traceback
        # from every spawned worker (a resumed run is checked by train() with its saved config).
        from gcs.train.envs import probe_env

        try:
            probe_env(cfg.env_id, cfg.env_make_kwargs())
        except ValueError as e:
            log.error("bad env settings: %s", e)
            return 2
    try:
        device = device_from_args(args, "the learner (simulator workers stay on the CPU)")
    except DeviceError as e:
        log.error("%s", e)
        return 2
    if args.out is None:
        if args.resume:
            log.error("--resume needs --out: the run directory to continue")
            return 2
        env = cfg.env_id.split(":")[-1]
        args.out = f"runs/{env}__{cfg.exp_name}__{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
        log.info("run directory: %s", args.out)
    # SB3's learn() polls no stop flag: SIGTERM (docker stop, a scheduler) and SIGINT raise
    # KeyboardInterrupt in it; the workers are stopped and the last periodic checkpoint stands.
    interrupt_on_signals()
    try:
        res = train(
            cfg,
            Path(args.out),
            resume=args.resume,
            zenoh_opts=ZenohOptions.from_args(args),
            progress=not args.no_progress,
            device=device,
        )
    except EnvConfigError as e:
        log.error("bad env settings: %s", e)
        return 2
    except (TrainError, WorkerLostError, WorkerError) as e:
        log.error("%s", e)
        return 3
    except KeyboardInterrupt as e:
        from gcs.train.checkpoint import latest_checkpoint

        last = latest_checkpoint(Path(args.out))
        why = e or "SIGINT"
        if last is None:
            log.error("interrupted (%s) before the first checkpoint: nothing to resume in %s", why, args.out)
        else:
            log.error("interrupted (%s): the last checkpoint is %s (continue with --resume)", why, last)
        return 130
    log.info(
        "done: %d steps, %d episodes, %.0f s, %.1f steps/s; checkpoint %s; policy %s",
        res.steps,
        res.episodes,
        res.wall_s,
        res.sps,
        res.checkpoint,
        res.policy,
    )
    return 0
