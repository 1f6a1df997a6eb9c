"""Mean Safe Flight (the paper's metric) and net progress.

Safe flight is the path length in the horizontal plane, summed step by step, from the start until
the first collision (or the cap). Beside it, net progress: the farthest horizontal distance from
the start, and the area of distinct ``cell_m`` cells visited, so circling in an open hall does not
pass for flying.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class FlightAccount:
    """Accumulates one flight. Positions in metres, world frame, z up."""

    cell_m: float = 1.0
    cap_m: float | None = None
    distance_m: float = 0.0
    max_reach_m: float = 0.0
    collided: bool = False
    steps: int = 0
    start: tuple[float, float] | None = None
    last: tuple[float, float] | None = None
    cells: set[tuple[int, int]] = field(default_factory=set)
    path: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, x: float, y: float, z: float = 0.0) -> float:
        """Record a position; returns the horizontal distance added (0 after a collision/cap)."""
        if self.done:
            return 0.0
        self.path.append((x, y, z))
        self.cells.add((math.floor(x / self.cell_m), math.floor(y / self.cell_m)))
        if self.start is None:
            self.start = self.last = (x, y)
            return 0.0
        assert self.last is not None
        step = math.hypot(x - self.last[0], y - self.last[1])
        self.last = (x, y)
        self.distance_m += step
        self.steps += 1
        self.max_reach_m = max(self.max_reach_m, math.hypot(x - self.start[0], y - self.start[1]))
        return step

    def collide(self) -> None:
        self.collided = True

    @property
    def capped(self) -> bool:
        return self.cap_m is not None and self.distance_m >= self.cap_m

    @property
    def done(self) -> bool:
        return self.collided or self.capped

    @property
    def area_m2(self) -> float:
        return len(self.cells) * self.cell_m * self.cell_m

    @property
    def safe_flight_m(self) -> float:
        if self.cap_m is not None:
            return min(self.distance_m, self.cap_m)
        return self.distance_m


@dataclass(frozen=True)
class MsfSummary:
    runs: int
    mean_m: float
    max_m: float
    min_m: float
    std_m: float
    collisions: int
    mean_reach_m: float
    mean_area_m2: float

    def row(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def summarise(flights: Sequence[FlightAccount]) -> MsfSummary:
    if not flights:
        raise ValueError("no flights to summarise")
    d = np.array([f.safe_flight_m for f in flights], dtype=np.float64)
    return MsfSummary(
        runs=len(flights),
        mean_m=float(d.mean()),
        max_m=float(d.max()),
        min_m=float(d.min()),
        std_m=float(d.std()),
        collisions=sum(f.collided for f in flights),
        mean_reach_m=float(np.mean([f.max_reach_m for f in flights])),
        mean_area_m2=float(np.mean([f.area_m2 for f in flights])),
    )
