"""Atomic training checkpoints: SB3's zip (weights, optimiser, step count) plus the contract.

Layout of a run directory::

    <out>/checkpoints/latest.zip          the newest checkpoint (written to a tmp file, then os.replace)
    <out>/checkpoints/step_<N>.zip        kept copies (the newest ``keep`` of them, or all)
    <out>/checkpoints/latest.json         human-readable summary of latest.zip (not authoritative)

Each zip holds SB3's ``data`` (with ``num_timesteps``, the schedules and ``mavnav_train``: the
training config, episode count, view contract and git commit) and ``policy.optimizer.pth`` (Adam's
moments), and the contract stamp ``mavnav_contract.json`` read by :func:`gcs.policy.files.load_policy`.
A checkpoint is only ever written between rollouts, so resuming loses nothing inside a rollout
and a ``kill -9`` loses at most one checkpoint interval.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

from gcs.policy.files import stamp_sb3_zip

log = logging.getLogger(__name__)

LATEST = "latest.zip"


def checkpoint_dir(out: Path) -> Path:
    return out / "checkpoints"


def latest_checkpoint(out: Path) -> Path | None:
    p = checkpoint_dir(out) / LATEST
    return p if p.is_file() else None


def save_checkpoint(
    model: Any, out: Path, contract: dict[str, Any], meta: dict[str, Any], keep: int = 3
) -> Path:
    """Write ``latest.zip`` atomically (and a numbered copy); returns the path of latest.zip.

    Only the newest ``keep`` numbered copies stay (``keep=0``: all of them).
    """
    d = checkpoint_dir(out)
    d.mkdir(parents=True, exist_ok=True)
    steps = int(model.num_timesteps)
    model.mavnav_train = meta  # saved in SB3's data, so one file holds everything resume needs
    tmp = d / f".latest.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        model.save(f)
        f.flush()
        os.fsync(f.fileno())
    stamp_sb3_zip(tmp, contract, {**meta.get("summary", {}), "steps": steps})
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    numbered = d / f"step_{steps:09d}.zip"
    shutil.copyfile(tmp, numbered.with_suffix(".zip.tmp"))
    os.replace(numbered.with_suffix(".zip.tmp"), numbered)
    final = d / LATEST
    os.replace(tmp, final)
    # Write the readable summary after the zip, and atomically too.
    summary = {"steps": steps, "path": str(final), **meta.get("summary", {})}
    jtmp = d / ".latest.json.tmp"
    jtmp.write_text(json.dumps(summary, indent=1))
    os.replace(jtmp, d / "latest.json")
    if keep > 0:
        for old in sorted(d.glob("step_*.zip"))[:-keep]:
            old.unlink(missing_ok=True)
    log.info("checkpoint at step %d: %s", steps, final)
    return final
