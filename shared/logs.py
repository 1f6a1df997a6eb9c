"""Logging set up once in each program's ``main``."""

from __future__ import annotations

import logging
import os


def setup_logging(verbose: int = 0) -> None:
    level = logging.DEBUG if verbose > 1 else logging.INFO if verbose >= 0 else logging.WARNING
    level = getattr(logging, os.environ.get("MAVNAV_LOG", "").upper(), level)
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )
