"""Arenas as data: they build, round-trip through JSON, have free starts and stay connected."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.arenas import ARENAS, ArenaSpec, MetaConfig, StartSampler, arena_map, arena_stats, build_arena
from sim.world import World


@pytest.mark.parametrize(
    ("name", "density"), [(a, "medium") for a in ARENAS] + [("testbed", "low"), ("testbed", "high")]
)
def test_arena_builds_with_free_starts(name: str, density: str) -> None:
    spec = build_arena(name, density, seed=0)
    assert ArenaSpec.from_json(spec.to_json()) == spec
    stats = arena_stats(spec)
    assert stats["obstacles"] > 5 and 0 < stats["free_m2"] < stats["floor_m2"]
    sampler = StartSampler(spec)
    w = World(spec)
    try:
        w.set_inflation(0.12, 0.12, 0.07)
        for i in range(10):
            pose = sampler.fixed(i)
            assert not w.inside((pose.x, pose.y, pose.z))
            assert sampler.fixed(i) == pose
    finally:
        w.close()


def _components(spec: ArenaSpec, clearance: float) -> list[int]:
    occ = arena_map(spec, 0.1, inflate_m=clearance).occupancy
    _, _, stats, _ = cv2.connectedComponentsWithStats((~occ).astype(np.uint8), connectivity=4)
    return sorted((int(a) for a in stats[1:, cv2.CC_STAT_AREA]), reverse=True)


@pytest.mark.parametrize(
    ("name", "density"), [("hallway", "medium"), ("testbed", "high"), ("warehouse", "medium")]
)
def test_held_out_arenas_are_one_connected_space(name: str, density: str) -> None:
    # At the vehicle's clearance (0.12 m) plus a little, all free space is one region.
    comps = _components(build_arena(name, density, 0), 0.2)
    assert comps[0] > 0.98 * sum(comps)


def test_testbed_densities_increase() -> None:
    counts = [arena_stats(build_arena("testbed", d, 0))["obstacles"] for d in ("low", "medium", "high")]
    assert counts[0] < counts[1] < counts[2]


def test_meta_layouts_vary_and_stay_connected() -> None:
    specs = [build_arena("meta", seed=s) for s in range(12)]
    assert len({s.to_json() for s in specs}) == 12
    for s in specs:
        comps = _components(s, 0.2)
        assert comps[0] > 0.95 * sum(comps), s.notes


def test_meta_corridors_are_opt_in_narrow_and_connected() -> None:
    # Off by default: the layouts (and so every trained policy's training distribution) are unchanged.
    assert build_arena("meta", seed=3).to_json() == build_arena("meta", seed=3, meta=MetaConfig()).to_json()
    cfg = MetaConfig.from_dict({"corridor_p": 0.4, "corridor_m": [2.5, 3.5]})
    specs = [build_arena("meta", seed=s, meta=cfg) for s in range(12)]
    with_corridors = [s for s in specs if s.notes["corridors"] > 0]
    assert len(with_corridors) >= 6 and sum(s.notes["corridors"] for s in specs) >= 8
    for s in with_corridors:  # corridor_m, to the 0.25 m grid
        assert 2.25 <= s.notes["corridor_min_m"] <= s.notes["corridor_max_m"] <= 3.75
    for s in specs:
        comps = _components(s, 0.2)
        assert comps[0] > 0.95 * sum(comps), s.notes
    with pytest.raises(ValueError, match="unknown meta arena keys"):
        MetaConfig.from_dict({"corridor_pct": 0.4})
    with pytest.raises(ValueError, match="corridor_p"):
        MetaConfig.from_dict({"corridor_p": 1.5})


def test_meta_loops_are_opt_in_corridors_round_solid_blocks() -> None:
    """``loop_p``: corridors round one or two solid blocks, one connected space, the start poses in
    the corridors; off by default (the layouts every policy was trained on are unchanged)."""
    from sim.arenas import StartSampler

    assert (
        build_arena("meta", seed=5).to_json()
        == build_arena("meta", seed=5, meta=MetaConfig(loop_p=0.0)).to_json()
    )
    cfg = MetaConfig.from_dict({"loop_p": 1.0})
    specs = [build_arena("meta", seed=s, meta=cfg) for s in range(10)]
    assert {s.notes["loop_blocks"] for s in specs} == {1.0, 2.0}
    for spec in specs:
        comps = _components(spec, 0.2)
        assert comps[0] > 0.95 * sum(comps), spec.notes
        # Each block is solid: one large occupied region (6-14 m a side) that the corridors go round.
        occ = arena_map(spec, 0.1).occupancy
        _, _, stats, _ = cv2.connectedComponentsWithStats(occ.astype(np.uint8), connectivity=4)
        big = [a * 0.01 for a in stats[1:, cv2.CC_STAT_AREA] if a * 0.01 > 30.0]
        assert len(big) == spec.notes["loop_blocks"], (big, spec.notes)
        sampler = StartSampler(spec)
        m = sampler.map
        for k in range(20):
            p = sampler.fixed(k, seed=1)
            i, j = int((p.y - m.extent[2]) / m.cell_m), int((p.x - m.extent[0]) / m.cell_m)
            assert not m.occupancy[i, j]
        # A corridor (2.5-3.5 m on the 0.25 m grid) all round: the outer ring is free at mid-height.
        assert 2.25 <= spec.notes["corridor_min_m"] <= spec.notes["corridor_max_m"] <= 3.75
    with pytest.raises(ValueError, match="loop_p"):
        MetaConfig.from_dict({"loop_p": -0.1})


def test_hallway_corridors_are_loop_wide() -> None:
    spec = build_arena("hallway")
    assert 2.5 <= spec.notes["corridor_width_m"] <= 3.0 and spec.height_m == 3.0
    assert spec.notes["loop_length_m"] > 100
