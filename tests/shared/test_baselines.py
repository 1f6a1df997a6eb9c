"""The random and straight baselines: one implementation (shared.baselines) and its seeding rule."""

from __future__ import annotations

import numpy as np

from shared.baselines import RandomActor, StraightActor
from shared.grid import ActionGrid

VIEW = np.zeros((128, 128), np.uint8)


def test_random_draws_uniformly_from_its_seed_and_restarts_the_same_way() -> None:
    a = RandomActor(7)
    first = [a.act(VIEW)[0] for _ in range(50)]
    # One integers(49) per decision from default_rng(seed): the draws published in docs/results.md.
    assert first == [int(x) for x in np.random.default_rng(7).integers(49, size=50)]
    a.restart(7)
    assert [a.act(VIEW)[0] for _ in range(50)] == first
    _, probs = a.act(VIEW)
    assert probs.shape == (49,) and np.allclose(probs, 1 / 49)
    assert all(0 <= x < 49 for x in first) and len(set(first)) > 10


def test_straight_is_the_grid_centre() -> None:
    action, probs = StraightActor().act(VIEW)
    assert action == ActionGrid().straight_action == 24 and probs[24] == 1.0 and probs.sum() == 1.0
