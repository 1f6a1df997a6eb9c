"""The world: metric depth, field of view, and layouts swapped without leaking or ghosting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.arenas import ArenaSpec, MetaConfig, _shell, box_from_bounds, build_arena
from sim.camera import hfov_deg
from sim.world import World


def wall_room(x_wall: float) -> ArenaSpec:
    boxes = _shell(0.0, 20.0, -10.0, 10.0, 6.0, 0, (0.8, 0.8, 0.8))
    boxes.append(box_from_bounds((x_wall, -10.0, 0.0), (x_wall + 0.2, 10.0, 6.0), "wall"))
    return ArenaSpec("wall", (0.0, 20.0, -10.0, 10.0), 6.0, boxes)


def test_depth_is_metric_z_depth_with_the_tello_fov() -> None:
    w = World(wall_room(5.0))
    try:
        # Body at x = 1, the lens 5 cm ahead of it: a fronto-parallel wall at x = 5 is 3.95 m away
        # everywhere (z-depth, not range).
        rgb, depth = w.render_rgbd((1.0, 0.0, 3.0), 0.0, 128, 96)
        assert rgb.shape == (96, 128, 3)
        np.testing.assert_allclose(depth, 3.95, atol=0.01)
        assert hfov_deg(128, 96) == pytest.approx(70.7, abs=0.1)
        # Turned 30 deg clockwise (towards -y) the z-depth at the image centre is 3.95 / cos 30.
        _, d30 = w.render_rgbd((1.0 - 0.05 * math.cos(math.radians(30)) + 0.05, 0.0, 3.0), 30.0, 128, 96)
        assert d30[48, 64] == pytest.approx(3.95 / math.cos(math.radians(30)), rel=0.01)
    finally:
        w.close()


def test_layout_swaps_leave_no_ghosts_and_reuse_meshes() -> None:
    a, b = build_arena("meta", seed=1), build_arena("meta", seed=2)
    w = World(a)
    fresh = World(a)
    try:
        pose = ((a.extent[0] + a.extent[1]) / 2, (a.extent[2] + a.extent[3]) / 2, 1.2)
        _, before = fresh.render_rgbd(pose, 45.0, 128, 96)
        w.build(b)
        w.build(a)
        _, after = w.render_rgbd(pose, 45.0, 128, 96)
        np.testing.assert_array_equal(after, before)
        for seed in range(3, 60):
            w.build(build_arena("meta", seed=seed))
        # Quantised sizes: a bounded catalogue of meshes (pybullet never frees one).
        n = w.mesh_count
        for seed in range(60, 90):
            w.build(build_arena("meta", seed=seed))
        assert n < 200 and w.mesh_count - n < 10
        # Loop layouts' solid blocks come in catalogue strips: the catalogue stays bounded too.
        loops = MetaConfig(loop_p=1.0, corridor_m=(2.5, 3.5))
        for seed in range(90, 130):
            w.build(build_arena("meta", seed=seed, meta=loops))
        n = w.mesh_count
        for seed in range(130, 150):
            w.build(build_arena("meta", seed=seed, meta=loops))
        assert n < 300 and w.mesh_count - n < 10
    finally:
        w.close()
        fresh.close()
