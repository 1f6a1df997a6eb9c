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
    parser = argparse.ArgumentParser(
        allow_abbrev=False, prog=prog, description=doc, conflict_handler="resolve"
    )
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
    from shared.dataclass_cli import add_dataclass_args
    from shared.transport import add_zenoh_args
    from sim import tello
    from sim.config import TruthDepthConfig, WorldConfig

    parser = _base("python -m sim --tello", tello.__doc__)
    parser.add_argument("--tello", action="store_true", help="run the Tello SDK emulator (this program)")
    add_dataclass_args(parser, WorldConfig, fill_defaults=True)
    add_dataclass_args(parser, TruthDepthConfig, fill_defaults=True)
    tello.add_arguments(parser)
    add_zenoh_args(parser)
    return parser


def build_worker_parser() -> argparse.ArgumentParser:
    """``python -m sim worker``: ``WorkerConfig``'s flags and the Zenoh flags."""
    from sim import worker

    parser = _base("python -m sim worker", worker.__doc__)
    worker.add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Until a tool installs its own handler (after it has opened its session), Ctrl-C or SIGTERM
    # unwinds through the context managers instead of killing the process mid-start-up.
    exit_on_signals(0)
    # The box has 2 cores shared by many processes: keep numpy/OpenCV single-threaded.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sim.config import parse_config

    if argv and argv[0] == "worker":
        from sim import worker

        wcfg, args = parse_config(build_worker_parser(), argv[1:], worker.WorkerConfig.from_args)
        setup_logging(args.verbose)
        return int(worker.run(wcfg, args))
    if "--tello" in argv:
        from sim import tello

        tcfg, args = parse_config(build_tello_parser(), argv, tello.config_from_args)
        setup_logging(args.verbose)
        return int(tello.run(tcfg, args))
    from sim import node

    ncfg, args = parse_config(build_parser(), argv, node.NodeConfig.from_args)
    setup_logging(args.verbose)
    return node.run(ncfg, args)


if __name__ == "__main__":
    sys.exit(main())
