"""Small arenas for the simulator's tests (real pybullet worlds, built in milliseconds)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from sim.arenas import ArenaSpec, _shell, box_from_bounds
from sim.vehicle import Vehicle, VehicleConfig
from sim.world import World

#: A thick wall across the room at x = 8..8.3 and a 5 cm panel at x = 4.0..4.05 (y 0..5 only).
WALL_X = 8.0
PANEL_X = 4.0
PANEL_T = 0.05


def room_spec() -> ArenaSpec:
    boxes = _shell(0.0, 10.0, 0.0, 10.0, 3.0, 0, (0.8, 0.8, 0.8))
    boxes.append(box_from_bounds((WALL_X, 0.0, 0.0), (WALL_X + 0.3, 10.0, 3.0), "wall"))
    boxes.append(box_from_bounds((PANEL_X, 0.0, 0.0), (PANEL_X + PANEL_T, 5.0, 3.0), "panel"))
    boxes.append(box_from_bounds((1.0, 8.0, 0.0), (2.0, 9.0, 0.5), "box"))
    return ArenaSpec("room", (0.0, 10.0, 0.0, 10.0), 3.0, boxes)


@pytest.fixture(scope="module")
def room_world() -> Iterator[World]:
    w = World(room_spec())
    try:
        yield w
    finally:
        w.close()


@pytest.fixture
def vehicle(room_world: World) -> Vehicle:
    """A landed vehicle at (2, 7) facing +x (east), clear of the panel (which ends at y = 5)."""
    v = Vehicle(room_world, VehicleConfig())
    v.reset((2.0, 7.0, 0.0), 0.0, flying=False)
    return v
