"""How metric students read what is near: on the pilot's own frames and on the held-out arenas.

    .venv/bin/python -m analysis.student_near [NAME=STUDENT ...] [--cache DIR] [--json FILE]

For each student file (default: the shipped metric student), per frame set and band of true depth
(``gcs.depth.metrics.near_read_far``): the share of pixels read more than 1.5 times too far (what
the pilot crashes on) and more than 1.5 times too near (what makes its reflex refuse clear moves).

The frame sets:

- ``pilot, randomised``: ``--frames`` decisions of the shipped pilot (the shipped policy and
  reflex on the shipped metric student, ``gcs.depth.onpolicy``) through meta layouts with
  corridors from seed ``--seed`` (7000: clear of the pilot frames depth-train trains on, 5000 on,
  and of the reflex's tuning and validation layouts), with depth-train's randomised appearance
  and lights;
- ``pilot, default``: the same flights with the simulator's default appearance, as `gcs eval`
  flies them;
- ``hallway``, ``testbed``, ``warehouse``: depth-train's held-out frames (``--held-out-frames``,
  300 each by default, its seeds), so the figures match the students' reports.

Frames are collected once per ``--cache``, by depth-train's own collection
(``gcs.commands.depth_train.cached_frames`` and ``held_out_frames``: the same file names, so its
cache serves both).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gcs.depth.data import FrameSet

log = logging.getLogger("analysis.student_near")


def frame_sets(frames: int, seed: int, held_out_frames: int, cache: Path | None) -> dict[str, Any]:
    from gcs.assets import shipped_metric_student, shipped_policy
    from gcs.commands.depth_train import HELD_OUT, RANDOMISATION, cached_frames
    from gcs.commands.depth_train import held_out_frames as held_out
    from gcs.depth.onpolicy import collect_pilot

    sets: dict[str, Any] = {}
    for label, rand in (("pilot, randomised", RANDOMISATION), ("pilot, default", None)):
        kw: dict[str, Any] = {"meta": {"corridor_p": 0.4}, **({"randomisation": rand} if rand else {})}
        tag = "" if rand else "-default"

        def collect(tick: Callable[[int], None], kw: dict[str, Any] = kw) -> FrameSet:
            return collect_pilot(
                frames,
                seed,
                policy=shipped_policy(),
                student=shipped_metric_student(),
                env_kwargs=kw,
                progress=tick,
            )

        sets[label], _ = cached_frames(
            cache, f"pilot-eval-{frames}-{seed}{tag}.npz", f"frames {label}", frames, collect
        )
    if held_out_frames:
        held, _ = held_out(held_out_frames, cache_dir=cache, arenas=HELD_OUT)
        sets.update(held)
    return sets


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "students",
        nargs="*",
        metavar="NAME=STUDENT",
        help="metric student files to score (default: shipped=models/student/metric.safetensors)",
    )
    ap.add_argument("--frames", type=int, default=600, help="pilot frames per set (default: 600)")
    ap.add_argument("--seed", type=int, default=7000, help="first layout the pilot flies (default: 7000)")
    ap.add_argument(
        "--held-out-frames",
        type=int,
        default=300,
        help="frames per held-out arena, depth-train's (default: 300; 0: none)",
    )
    ap.add_argument("--cache", type=Path, help="directory to keep/reuse the frames (.npz)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.held_out_frames < 0:
        ap.error("--frames must be >= 1 and --held-out-frames >= 0")
    students: dict[str, Path] = {}
    for item in args.students or ["shipped=models/student/metric.safetensors"]:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            ap.error(f"{item!r}: give each student as NAME=FILE")
        students[name] = Path(path)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")

    import numpy as np
    import torch

    from gcs.depth.base import DepthModelError
    from gcs.depth.metrics import NEAR_BANDS_M, near_read_far
    from gcs.depth.student import load_student
    from gcs.depth.train import predict

    torch.set_num_threads(1)
    nets = {}
    for name, path in students.items():
        try:
            nets[name], meta = load_student(path)
        except DepthModelError as e:
            log.error("%s: %s", name, e)
            return 2
        if meta.output != "metric":
            log.error("%s: %s is a relative student; only a metric one reads metres", name, path)
            return 2
    sets = frame_sets(args.frames, args.seed, args.held_out_frames, args.cache)
    out: dict[str, dict[str, Any]] = {}
    for set_name, fs in sets.items():
        out[set_name] = {
            name: near_read_far(predict(net, fs.rgb), fs.depth.astype(np.float32))
            for name, net in nets.items()
        }
    bands = [f"{lo}-{hi} m" for lo, hi in NEAR_BANDS_M]  # near_read_far's keys
    lines = ["| frames | student | " + " | ".join(f"{b} far / near" for b in bands) + " |"]
    lines.append("|---|---|" + "---|" * len(bands))
    for set_name, by_student in out.items():
        for name, by_band in by_student.items():
            cells = " | ".join(f"{by_band[b]['read_far']:.1%} / {by_band[b]['read_near']:.1%}" for b in bands)
            lines.append(f"| {set_name} ({len(sets[set_name])}) | {name} | {cells} |")
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json is not None:
        args.json.write_text(
            json.dumps({"students": {k: str(v) for k, v in students.items()}, "sets": out}, indent=1) + "\n"
        )
        log.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        # Frames already collected stay in --cache; a set cut short is not written.
        sys.stderr.write("interrupted: no figures written\n")
        raise SystemExit(130) from None
