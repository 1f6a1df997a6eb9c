"""``python -m sim``: the simulator on the shared Zenoh keys (or as a Tello over UDP, or a worker)."""

from __future__ import annotations

import argparse
import sys

from shared.logs import setup_logging
from shared.transport import add_zenoh_args


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    add_zenoh_args(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    return 2


if __name__ == "__main__":
    sys.exit(main())
