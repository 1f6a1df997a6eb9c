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

Frames are collected once per ``--cache`` (the same file names as depth-train's, so its cache
serves both).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("analysis.student_near")

#: depth-train's held-out arenas and their collection seeds (gcs.commands.depth_train._held_out).
HELD_OUT_SEEDS = {"hallway": (10_000, 0), "testbed": (10_001, 1), "warehouse": (10_002, 2)}
RANDOMISED = {"appearance": True, "lighting": True}


def _cached(cache: Path | None, name: str, collect: Any) -> Any:
    from gcs.depth.data import FrameSet

    path = None if cache is None else cache / name
    if path is not None and path.is_file():
        log.info("reusing %s", path)
        return FrameSet.load(str(path))
    t0 = time.monotonic()
    fs = collect()
    log.info("collected %s (%d frames) in %.0f s", name, len(fs), time.monotonic() - t0)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fs.save(str(path))
    return fs


def frame_sets(frames: int, seed: int, held_out_frames: int, cache: Path | None) -> dict[str, Any]:
    from gcs.assets import shipped_metric_student, shipped_policy
    from gcs.depth.data import collect_sim
    from gcs.depth.onpolicy import collect_pilot

    sets: dict[str, Any] = {}
    for label, rand in (("pilot, randomised", RANDOMISED), ("pilot, default", None)):
        kw: dict[str, Any] = {"meta": {"corridor_p": 0.4}, **({"randomisation": rand} if rand else {})}
        tag = "" if rand else "-default"
        sets[label] = _cached(
            cache,
            f"pilot-eval-{frames}-{seed}{tag}.npz",
            lambda kw=kw: collect_pilot(
                frames, seed, policy=shipped_policy(), student=shipped_metric_student(), env_kwargs=kw
            ),
        )
    for arena, (cseed, kseed) in HELD_OUT_SEEDS.items() if held_out_frames else ():
        sets[arena] = _cached(
            cache,
            f"{arena}-{held_out_frames}-{cseed}-320x240.npz",
            lambda arena=arena, cseed=cseed, kseed=kseed: collect_sim(
                arena, held_out_frames, cseed, render_wh=(320, 240), env_kwargs={"seed": kseed}
            ),
        )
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
    from gcs.depth.metrics import near_read_far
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
    lines = [
        "| frames | student | "
        + " | ".join(f"{b} far / near" for b in next(iter(out.values()))[next(iter(nets))])
        + " |"
    ]
    lines.append("|---|---|" + "---|" * len(next(iter(out.values()))[next(iter(nets))]))
    for set_name, by_student in out.items():
        for name, bands in by_student.items():
            cells = " | ".join(f"{v['read_far']:.1%} / {v['read_near']:.1%}" for v in bands.values())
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
