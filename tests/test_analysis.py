"""The move clearance of ``analysis.crash_clearance`` (what its crash figures are made of)."""

from __future__ import annotations

import numpy as np

from analysis.crash_clearance import clearances
from shared.grid import ActionGrid


def test_a_move_reads_the_depth_in_its_own_direction() -> None:
    grid = ActionGrid()
    wall = np.full((240, 320), 1.0, dtype=np.float32)
    assert np.allclose(clearances(wall, grid, 11.0), 1.0)
    # A post at 0.3 m on the left third of the image, open space (6 m) elsewhere.
    scene = np.full((240, 320), 6.0, dtype=np.float32)
    scene[:, :100] = 0.3
    c = clearances(scene, grid, 11.0)
    left, straight, right = grid.centre * grid.steps, grid.straight_action, grid.centre * grid.steps + 6
    assert np.isclose(c[left], 0.3) and c[straight] == 6.0 and c[right] == 6.0
    # Mirrored scene, mirrored clearances.
    assert np.allclose(clearances(scene[:, ::-1].copy(), grid, 11.0), c[[grid.mirror(a) for a in range(49)]])
