"""``python -m edge``: relay between a Tello and Zenoh, with failsafes."""

from __future__ import annotations

import argparse
import sys

from shared.logs import setup_logging
from shared.transport import add_zenoh_args


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m edge", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("--tello-ip", default="192.168.10.1")
    parser.add_argument("--tello-cmd-port", type=int, default=8889)
    parser.add_argument("--tello-state-port", type=int, default=8890)
    parser.add_argument("--tello-video-port", type=int, default=11111)
    add_zenoh_args(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    return 2


if __name__ == "__main__":
    sys.exit(main())
