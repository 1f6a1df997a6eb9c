"""``python -m sim``: the simulator on the shared Zenoh keys (or as a Tello over UDP, or a worker).

- ``python -m sim [--arena ...] [zenoh flags]``: the simulator node (see ``sim/node.py``).
- ``python -m sim --tello ...``: the Tello SDK emulator over UDP (``sim/tello.py``).
- ``python -m sim worker ...``: a remote training env served over Zenoh (``sim/worker.py``).
"""

from __future__ import annotations

import argparse
import os
import sys

from shared.lifecycle import exit_on_signals
from shared.logs import setup_logging


def _base(prog: str, doc: str | None) -> argparse.ArgumentParser:
    # "resolve": a sub-tool may define its own -v; the last definition wins, without an error.
    parser = argparse.ArgumentParser(prog=prog, description=doc, conflict_handler="resolve")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    return parser


def build_parser() -> argparse.ArgumentParser:
    from sim import node

    parser = _base("python -m sim", __doc__)
    parser.add_argument(
        "--tello",
        action="store_true",
        help="run the Tello SDK emulator instead (see python -m sim --tello -h)",
    )
    node.add_arguments(parser)
    return parser


def build_tello_parser() -> argparse.ArgumentParser:
    """``python -m sim --tello``: only the flags the emulator uses (the world's, truth depth, Zenoh
    and its own), so a node flag such as ``--rate`` is an error here, not silently ignored."""
    from shared.transport import add_zenoh_args
    from sim import node, tello

    parser = _base("python -m sim --tello", tello.__doc__)
    parser.add_argument("--tello", action="store_true", help="run the Tello SDK emulator (this program)")
    node.add_world_arguments(parser)
    node.add_depth_arguments(parser)
    tello.add_arguments(parser)
    add_zenoh_args(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Until a tool installs its own handler (after it has opened its session), Ctrl-C or SIGTERM
    # unwinds through the context managers instead of killing the process mid-start-up.
    exit_on_signals(0)
    # The box has 2 cores shared by many processes: keep numpy/OpenCV single-threaded.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if argv and argv[0] == "worker":
        from sim import worker

        p = _base("python -m sim worker", worker.__doc__)
        worker.add_arguments(p)
        args = p.parse_args(argv[1:])
        setup_logging(args.verbose)
        return int(worker.run(args))
    if "--tello" in argv:
        from sim import tello

        args = build_tello_parser().parse_args(argv)
        setup_logging(args.verbose)
        return int(tello.run(args))
    from sim import node

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    return node.run(args)


if __name__ == "__main__":
    sys.exit(main())
