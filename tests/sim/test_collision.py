"""Swept collision: walls, a thin panel crossed in one full step, and a cross-check by sampling."""

from __future__ import annotations

import numpy as np
import pytest

from sim.arenas import build_arena
from sim.vehicle import Vehicle, VehicleConfig
from sim.world import World
from tests.sim.conftest import PANEL_T, PANEL_X, WALL_X


def test_full_step_through_a_thin_panel_is_caught(room_world: World) -> None:
    v = Vehicle(room_world, VehicleConfig())
    grow = v.cfg.grow_m[0]
    # Both ends of this 0.4 m step are clear of the panel: only a swept test sees the crossing.
    x0 = PANEL_X - grow - 0.02
    x1 = x0 + 0.4
    assert x1 > PANEL_X + PANEL_T + grow
    assert not room_world.inside((x0, 2.0, 1.0)) and not room_world.inside((x1, 2.0, 1.0))
    v.reset((x0, 2.0, 1.0), 0.0, flying=True)
    flown, hit = v.teleport_step(0.0, 0.4, 0.0)
    assert hit and v.collided
    assert v.pos[0] < PANEL_X - grow  # stopped on the near side
    assert flown < 0.03
    assert v.pop_events()[0][0].code == "collision"


def test_the_same_step_beside_the_panel_is_free(room_world: World) -> None:
    v = Vehicle(room_world, VehicleConfig())
    v.reset((PANEL_X - 0.3, 5.0 + 0.2, 1.0), 0.0, flying=True)  # the panel ends at y = 5
    flown, hit = v.teleport_step(0.0, 0.4, 0.0)
    assert not hit and flown == pytest.approx(0.4)


def test_wall_head_on_and_at_an_angle(room_world: World) -> None:
    v = Vehicle(room_world, VehicleConfig())
    grow = v.cfg.grow_m[0]
    v.reset((WALL_X - 0.3, 7.0, 1.0), 0.0, flying=True)
    _, hit = v.teleport_step(0.0, 0.4, 0.0)
    assert hit and v.pos[0] == pytest.approx(WALL_X - grow, abs=0.01)
    # 45 degrees left of the wall normal: the contact point is where x reaches the grown wall.
    v.reset((WALL_X - 0.3, 7.0, 1.0), 0.0, flying=True)
    _, hit = v.teleport_step(-45.0, 0.4, 0.0)
    assert hit and v.pos[0] == pytest.approx(WALL_X - grow, abs=0.01) and v.pos[1] > 7.0


def test_climbing_into_the_ceiling_and_onto_a_box(room_world: World) -> None:
    v = Vehicle(room_world, VehicleConfig())
    v.reset((5.0, 7.0, 2.8), 0.0, flying=True)
    _, hit = v.teleport_step(0.0, 0.2, 0.3)
    assert hit and v.pos[2] < 3.0 - v.cfg.grow_m[2]
    # Facing north (+y, yaw -90 since yaw is clockwise), skimming the top of the box (y 8..9, 0.5 m high).
    v.reset((1.5, 7.6, 0.55), -90.0, flying=True)
    _, hit = v.teleport_step(0.0, 0.4, 0.0)
    assert hit


def test_the_collision_names_what_it_hit(room_world: World) -> None:
    """After a crash into the panel, the nearest obstacle is the panel (never the floor below)."""
    v = Vehicle(room_world, VehicleConfig())
    v.reset((PANEL_X - 0.3, 2.0, 1.0), 0.0, flying=True)
    _, hit = v.teleport_step(0.0, 0.4, 0.0)
    assert hit
    point, size = room_world.nearest_obstacle(v.pos)
    assert point == pytest.approx((PANEL_X, 2.0, 1.0), abs=1e-6)
    assert size == pytest.approx((PANEL_T, 5.0, 3.0))
    point, size = room_world.nearest_obstacle((1.5, 8.5, 0.6))  # just above the box
    assert point == pytest.approx((1.5, 8.5, 0.5)) and size == pytest.approx((1.0, 1.0, 0.5))


def test_sweep_agrees_with_dense_point_sampling() -> None:
    spec = build_arena("testbed", "high", seed=3)
    w = World(spec)
    try:
        w.set_inflation(0.12, 0.12, 0.07)
        rng = np.random.default_rng(0)
        n_hits = 0
        for _ in range(300):
            a = rng.uniform((1, 1, 0.3), (29, 29, 2.8))
            if w.inside(tuple(a)):
                continue
            d = rng.normal(size=3)
            d *= rng.uniform(0.1, 3.0) / np.linalg.norm(d)
            b = a + d
            frac = w.sweep(a, b)
            ts = np.linspace(0, 1, 801)
            inside = [w.inside(tuple(a + t * d)) for t in ts]
            if frac is None:
                assert not any(inside)
            else:
                n_hits += 1
                first = ts[int(np.argmax(inside))] if any(inside) else None
                # A grazing hit may fall between samples; otherwise the first sample inside is the hit.
                if first is not None:
                    assert first == pytest.approx(frac, abs=1.5 / 800)
        assert n_hits > 10
    finally:
        w.close()
