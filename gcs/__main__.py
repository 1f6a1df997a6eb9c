"""``python -m gcs``: the ground control station's tools, one subcommand each."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from shared.logs import setup_logging

log = logging.getLogger("gcs")

# Subcommand -> module in gcs.commands with ``add_arguments(parser)`` and ``run(args) -> int``.
# Modules are imported lazily so ``--help`` and light tools never load torch.
COMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("fly", "fly a vehicle (sim or drone) closed-loop: depth -> policy -> commands"),
    "demo": (
        "demo",
        "the main job (make run): the simulator and the pilot as two programs, their flight shown live",
    ),
    "train": ("train", "train the D-PPO policy with PPO on a simulator worker pool"),
    "dagger": ("dagger", "distil the sim-truth policy into one that flies on estimated depth (DAgger)"),
    "eval": ("evaluate", "Mean Safe Flight over seeded runs, with baselines, tables and plots"),
    "eval-sitl": ("eval_sitl", "Mean Safe Flight through sim --tello -> edge -> gcs fly (real processes)"),
    "depth-train": ("depth_train", "train the embedded student depth network on simulator data"),
    "depth-distill": ("depth_distill", "distil a teacher depth backend into the student on recorded frames"),
    "depth-export": ("depth_export", "export a depth backend to ONNX"),
    "policy-export": ("policy_export", "write a training checkpoint (.zip) as a flying policy file (.pt)"),
    "console": ("console", "the operator's live browser console: watch, take control, fly by keyboard, land"),
    "op": (
        "op",
        "send one operator command (takeoff, land, stop, emergency, release) and wait for its answer",
    ),
    "record": ("record", "record every message of a vehicle to an MCAP file"),
    "replay": ("replay", "publish a recording back on the vehicle's keys"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m gcs", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, allow_abbrev=False)
        mod = importlib.import_module(f"gcs.commands.{module}")
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        # Commands that keep something on Ctrl-C (train, dagger, fly, demo) say what themselves;
        # any other stops here in one line instead of a traceback.
        log.warning("interrupted: gcs %s stopped before it finished", args.command)
        return 130


if __name__ == "__main__":
    sys.exit(main())
