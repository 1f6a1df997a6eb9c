"""``python -m gcs policy-export``: a training checkpoint (SB3 .zip) as the flying policy file (.pt).

The trainer exports ``policy.pt`` only at the end of a run; this writes one from any checkpoint
(e.g. the one picked on the validation arenas) and checks that both give the same logits.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="an SB3 PPO checkpoint .zip written by gcs train")
    parser.add_argument(
        "--out", required=True, type=Path, metavar="FILE", help="the .pt policy file to write"
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from gcs.policy.files import ContractMismatchError, PolicyFileError, export_sb3, load_policy

    try:
        src = load_policy(args.checkpoint, expected_contract=None)
    except (FileNotFoundError, PolicyFileError, ContractMismatchError) as e:
        log.error("%s", e)
        return 2
    meta = {**src.meta, "exported_from": args.checkpoint.name}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    export_sb3(args.checkpoint, args.out, src.contract, meta)
    dst = load_policy(args.out, expected_contract=src.contract)
    obs = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (8, 1, 128, 128), dtype=np.uint8))
    with torch.no_grad():
        # DPPONet returns (logits, value): both must survive the export.
        err = max(float((a - b).abs().max()) for a, b in zip(src.net(obs), dst.net(obs), strict=True))
    if err > 1e-5:
        log.error("exported outputs differ from the checkpoint's by %.2e", err)
        return 1
    log.info(
        "wrote %s from %s (steps %s; logits and value equal to %.1e)",
        args.out,
        args.checkpoint,
        meta.get("steps"),
        err,
    )
    return 0
