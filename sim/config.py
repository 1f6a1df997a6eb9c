"""The configs that ``python -m sim`` (the node) and ``python -m sim --tello`` (the emulator) share.

Each dataclass is the command line (``shared.dataclass_cli``): a field ``start_index`` is the flag
``--start-index``, its help is the ``#:`` comment above it and the default shown is the field's.
A value the flag's type accepts but the program does not (a 4x4 camera) is refused by the
config's ``__post_init__`` with one ``ValueError`` line, which :func:`parse_config` turns into
argparse's own error (usage, one ``error:`` line, exit 2).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

from shared.messages import DepthDtype  # the header's dtypes, re-exported for sim
from sim.arenas import ArenaName, Density

T = TypeVar("T")

#: Rendered sizes the programs accept (a side under 8 px cannot be encoded; over 4096 is a typo).
SIZE_MIN, SIZE_MAX = 8, 4096


def check_size(name: str, size: tuple[int, int], lo: int = SIZE_MIN, hi: int = SIZE_MAX) -> None:
    """A ``ValueError`` naming the flag when a side of ``size`` is outside ``lo..hi``."""
    w, h = size
    if not (lo <= w <= hi and lo <= h <= hi):
        raise ValueError(f"{name} {w}x{h}: each side must be {lo}..{hi}")


@dataclass(frozen=True)
class WorldConfig:
    """The world the vehicle flies in (the node's and the emulator's)."""

    #: Arena.
    arena: ArenaName = "hallway"
    #: Obstacle density (the testbed arena only).
    density: Density = "medium"
    #: Arena layout seed (the same seed gives the same layout and textures).
    seed: int = 0
    #: Which fixed start pose of the arena (the same poses as `gcs eval`'s run N).
    start_index: int = 0

    def __post_init__(self) -> None:
        # numpy refuses a negative seed deep inside the arena builder: say so here, in one line.
        for flag, value in (("--seed", self.seed), ("--start-index", self.start_index)):
            if value < 0:
                raise ValueError(f"{flag} {value}: must be >= 0")


@dataclass(frozen=True)
class TruthDepthConfig:
    """Ground-truth metric depth on ``sim/depth``: the node and the emulator publish it alike."""

    #: Also publish ground-truth metric depth on the sim/depth key.
    publish_depth: bool = False
    #: Dtype of the published depth.
    depth_dtype: DepthDtype = "float16"


def parse_config(
    parser: argparse.ArgumentParser, argv: Sequence[str] | None, build: Callable[[argparse.Namespace], T]
) -> tuple[T, argparse.Namespace]:
    """``parser``'s arguments and the config ``build`` makes of them; a config's refusal
    (``ValueError``) is a usage error: argparse's one line and exit 2, never a traceback."""
    args = parser.parse_args(argv)
    try:
        return build(args), args
    except ValueError as e:
        parser.error(str(e))
