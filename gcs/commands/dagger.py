"""``python -m gcs dagger``: distil the sim-truth policy into one that flies on estimated depth.

Examples::

    python -m gcs dagger --out runs/dagger                       # the shipped policy as teacher
    python -m gcs dagger --config configs/dagger/student.json --out runs/dagger
    python -m gcs dagger --iterations 1 --steps-per-iter 256 --out /tmp/dagger-smoke

Every field of :class:`gcs.train.dagger.DaggerConfig` is a flag (``--help`` lists them with
their defaults); a JSON config file sets any of them and flags override it.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from gcs.train.dagger import DaggerConfig  # light: a dataclass, numpy only
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="DAgger config (JSON; flags override it)")
    parser.add_argument("--out", required=True, metavar="DIR", help="run directory")
    add_dataclass_args(parser, DaggerConfig)


def run(args: argparse.Namespace) -> int:
    try:
        base = DaggerConfig()
        if args.config:
            path = Path(args.config)
            if not path.is_file():
                raise FileNotFoundError(f"DAgger config not found: {path}")
            base = DaggerConfig.from_dict(json.loads(path.read_text()))
        cfg = dataclass_from_args(DaggerConfig, args, base)
        cfg.validate()
        for p in (cfg.teacher, cfg.init):
            if p is not None and not Path(p).is_file():
                raise FileNotFoundError(f"policy file not found: {p} (expected a .pt policy file)")
    except (ValueError, FileNotFoundError) as e:
        log.error("%s", e)
        return 2
    from gcs.train.dagger import run_dagger

    try:
        final = run_dagger(cfg, Path(args.out))
    except KeyboardInterrupt:
        log.warning("interrupted: the policies of finished iterations are in %s", args.out)
        return 130
    log.info("DAgger policy: %s", final)
    return 0
