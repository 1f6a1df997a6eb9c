"""``python -m gcs policy-export``: a checkpoint (SB3 .zip) or policy file (.pt) as the flying policy file.

The trainer exports ``policy.pt`` only at the end of a run; this writes one from any checkpoint
(e.g. the one picked on the validation arenas) and checks that both give the same logits and
value. ``--mirror-average`` writes a file that acts on the mirror-averaged logits (see
:mod:`gcs.policy.files`); the network inside is unchanged.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint", type=Path, help="an SB3 PPO checkpoint .zip written by gcs train, or a policy .pt"
    )
    parser.add_argument(
        "--out", required=True, type=Path, metavar="FILE", help="the .pt policy file to write"
    )
    parser.add_argument(
        "--mirror-average",
        action="store_true",
        help="act on the mean of the logits for the view and its left-right mirror (mirrored back)",
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from gcs.policy.files import ContractMismatchError, PolicyFileError, load_policy, save_policy

    try:
        src = load_policy(args.checkpoint, expected_contract=None)
    except (FileNotFoundError, PolicyFileError, ContractMismatchError) as e:
        log.error("%s", e)
        return 2
    meta = {**src.meta, "exported_from": args.checkpoint.name}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # load_policy already mapped a checkpoint's SB3 weights onto the network (as export_sb3 does).
    save_policy(args.out, src.net, src.contract, meta, mirror_average=args.mirror_average)
    dst = load_policy(args.out, expected_contract=src.contract)
    obs = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (8, 1, 128, 128), dtype=np.uint8))
    with torch.no_grad():
        # DPPONet returns (logits, value): both must survive the export.
        err = max(float((a - b).abs().max()) for a, b in zip(src.net(obs), dst.net(obs), strict=True))
    if err > 1e-5:
        log.error("exported outputs differ from the checkpoint's by %.2e", err)
        return 1
    log.info(
        "wrote %s from %s (steps %s; logits and value equal to %.1e; mirror average %s)",
        args.out,
        args.checkpoint,
        meta.get("steps"),
        err,
        "on" if dst.mirror_average else "off",
    )
    return 0
