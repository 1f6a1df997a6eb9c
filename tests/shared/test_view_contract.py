"""The versioned view contract: version 2 shows a frame-filling wall as near, version 1 as far."""

from __future__ import annotations

import numpy as np
import pytest

from shared.view import (
    DEFAULT_CONTRACT,
    FAR_REF_CONTRACT,
    FAR_REF_M,
    METRIC_SPAN_MIN,
    VIEW_VERSIONS,
    ViewContract,
    ViewContractError,
    check_view_source,
    contract_for_version,
    depth_to_view,
)


def _view(depth: np.ndarray, contract: ViewContract) -> np.ndarray:
    return depth_to_view(depth, "metric", METRIC_SPAN_MIN, contract=contract)


@pytest.mark.parametrize("wall_m", [0.6, 1.5, 3.0])
def test_a_wall_filling_the_frame_reads_far_in_version_1_and_near_in_version_2(wall_m: float) -> None:
    wall = np.full((96, 128), wall_m, np.float32)
    assert float(_view(wall, DEFAULT_CONTRACT).max()) == 0.0  # the failure version 2 exists for
    assert float(_view(wall, FAR_REF_CONTRACT).min()) == 1.0


def test_version_2_fades_from_near_to_far_around_the_far_reference() -> None:
    means = [
        float(_view(np.full((96, 128), d, np.float32), FAR_REF_CONTRACT).mean())
        for d in (3.9, 4.5, 4.9, FAR_REF_M + 1.0)
    ]
    assert means == sorted(means, reverse=True)
    assert means[0] == pytest.approx(1.0) and means[-1] == 0.0


def test_version_2_is_version_1_wherever_the_frame_sees_beyond_the_far_reference() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        # A floor and walls from 0.4 m out to a far end beyond far_ref_m, like a corridor.
        far = FAR_REF_M * rng.uniform(1.5, 6.0)
        rows = np.linspace(0.4, far, 96, dtype=np.float32)[:, None]
        depth = np.repeat(rows, 128, axis=1) * rng.uniform(0.8, 1.2, (96, 128)).astype(np.float32)
        np.testing.assert_array_equal(_view(depth, FAR_REF_CONTRACT), _view(depth, DEFAULT_CONTRACT))


def test_version_2_needs_metric_depth_and_says_why() -> None:
    inv = np.random.default_rng(1).uniform(0.1, 2.0, (48, 64)).astype(np.float32)
    depth_to_view(inv, "inverse", 0.1)  # version 1 takes relative depth
    with pytest.raises(ViewContractError, match=r"needs metric depth; .* gives inverse depth"):
        depth_to_view(inv, "inverse", 0.1, contract=FAR_REF_CONTRACT)
    with pytest.raises(ViewContractError, match="depth backend 'student'"):
        check_view_source(FAR_REF_CONTRACT, "inverse", "depth backend 'student'")
    check_view_source(FAR_REF_CONTRACT, "metric")


def test_recorded_contracts_read_by_version() -> None:
    # Files written before versioning carry no version: they are version 1.
    before = {
        "size": 128,
        "normalisation": "inverse-p2-p98",
        "low_pct": 2.0,
        "high_pct": 98.0,
        "resize": "squash-area",
    }
    assert ViewContract.from_dict(before) == DEFAULT_CONTRACT == contract_for_version(1)
    assert ViewContract.from_dict(FAR_REF_CONTRACT.to_dict()) == FAR_REF_CONTRACT == contract_for_version(2)
    assert FAR_REF_CONTRACT.needs_metric and not DEFAULT_CONTRACT.needs_metric
    assert VIEW_VERSIONS == (1, 2)
    with pytest.raises(ViewContractError, match=r"version 3: this build makes and reads versions 1, 2"):
        ViewContract.from_dict({**before, "version": 3})
    with pytest.raises(ViewContractError, match="far_ref_m must be > 0"):
        ViewContract(version=2, normalisation="inverse-p2-p98-far-ref")
    with pytest.raises(ViewContractError, match="normalises 'inverse-p2-p98-far-ref'"):
        ViewContract(version=2, far_ref_m=5.0)
    with pytest.raises(ViewContractError, match=r"unknown view contract keys \['gamma'\]"):
        ViewContract.from_dict({**before, "gamma": 1.0})
    with pytest.raises(ViewContractError, match="version"):
        ViewContract.from_dict({**before, "version": "two"})
    with pytest.raises(ViewContractError, match="version 7"):
        contract_for_version(7)
