"""`python -m gcs` subcommand (work in progress: see the issues)."""

from __future__ import annotations

import argparse
import logging

from shared.transport import add_zenoh_args

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    log.error("this subcommand is not built yet")
    return 2
