"""A device failure in flight (a CUDA error in depth or policy) hovers the vehicle and says why; warm-up.

The failures come from fakes that raise what torch raises on a GPU (``RuntimeError("CUDA error:
...")``, ``torch.cuda.OutOfMemoryError``): unit tests on :class:`gcs.pilot.pipeline.Pipeline`, then
a whole :class:`gcs.pilot.loop.Pilot` flying the test-side kinematic vehicle over real Zenoh.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
import zenoh

from gcs.depth.sim_truth import SimTruthBackend
from gcs.pilot.heuristic import HeuristicPolicy
from gcs.pilot.loop import Pilot, PilotConfig
from gcs.pilot.pipeline import Frame, Pipeline
from shared.camera import encode_jpeg
from shared.keys import Keyspace
from shared.transport import wait_until
from tests.gcs.test_fly_hover import FakeVehicle, Recorder

CUDA_ERROR = "CUDA error: an illegal memory access was encountered"


class FlakyActor:
    """The heuristic, or a CUDA error while ``failing`` is set (what a policy on a sick GPU does)."""

    name = "flaky"

    def __init__(self, error: Exception | None = None) -> None:
        self.inner = HeuristicPolicy()
        self.failing = False
        self.error = error or RuntimeError(CUDA_ERROR)
        self.calls = 0

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        self.calls += 1
        if self.failing:
            raise self.error
        return self.inner.act(view_u8, rng)


class FlatDepth:
    """A depth backend with a flat far wall, or ``error`` raised while set."""

    name = "flat"
    kind = "metric"
    span_min = 0.5
    diagnosis_only = True

    def __init__(self) -> None:
        self.error: Exception | None = None
        self.calls = 0

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.error is not None:
            raise self.error
        d = np.full((48, 64), 6.0, np.float32)
        d[:, :10] = 1.0
        return d


def _frame(i: int = 1) -> Frame:
    rgb = np.random.default_rng(i).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    return Frame(encode_jpeg(rgb), None, time.monotonic_ns(), i)


def test_policy_cuda_error_drops_the_frame_and_is_kept_until_a_frame_goes_through() -> None:
    actor = FlakyActor()
    pipe = Pipeline(FlatDepth(), actor)
    actor.failing = True
    assert pipe.decide(_frame(1)) is None
    assert pipe.drops.counts["policy_device_error"] == 1
    assert pipe.device_error is not None and pipe.device_error.startswith(
        f"policy: RuntimeError: {CUDA_ERROR}"
    )
    actor.failing = False
    d = pipe.decide(_frame(2))
    assert d is not None and 0 <= d.action < 49
    assert pipe.device_error is None


def test_depth_out_of_memory_is_a_device_error_and_other_failures_are_not() -> None:
    depth = FlatDepth()
    pipe = Pipeline(depth, FlakyActor())
    depth.error = torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 MiB")
    assert pipe.decide(_frame()) is None
    assert pipe.drops.counts["depth_device_error"] == 1 and pipe.device_error is not None
    assert pipe.device_error.startswith("depth: OutOfMemoryError")
    depth.error = None
    assert pipe.decide(_frame()) is not None and pipe.device_error is None
    # A run-time failure that is not the device's: dropped too, but no device hold.
    actor = FlakyActor(RuntimeError("mat1 and mat2 shapes cannot be multiplied"))
    pipe = Pipeline(FlatDepth(), actor)
    actor.failing = True
    assert pipe.decide(_frame()) is None
    assert pipe.drops.counts["policy_error"] == 1 and pipe.device_error is None


def test_a_policy_bug_is_not_swallowed() -> None:
    actor = FlakyActor(TypeError("act() got an unexpected keyword"))
    actor.failing = True
    with pytest.raises(TypeError):
        Pipeline(FlatDepth(), actor).decide(_frame())


def test_warm_up_runs_depth_and_policy_on_dummy_frames() -> None:
    depth, actor = FlatDepth(), FlakyActor()
    ms = Pipeline(depth, actor).warm_up(3)
    assert (depth.calls, actor.calls) == (3, 3) and ms >= 0
    # sim-truth has nothing to compute before its first truth frame: skipped, the policy still warms.
    actor = FlakyActor()
    Pipeline(SimTruthBackend(), actor).warm_up(2)
    assert actor.calls == 2
    depth = FlatDepth()
    depth.error = RuntimeError(CUDA_ERROR)
    with pytest.raises(RuntimeError, match="CUDA error"):
        Pipeline(depth, FlakyActor()).warm_up(1)


def test_a_failed_warm_up_never_takes_off(zenoh_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = zenoh_pair
    keys = Keyspace(vehicle="warmfail")
    rec = Recorder()
    subs = rec.attach(b, keys)
    depth = FlatDepth()
    depth.error = RuntimeError(CUDA_ERROR)
    pilot = Pilot(a, keys, depth, FlakyActor(), PilotConfig(takeoff=True, vehicle_wait_s=2.0))
    try:
        assert pilot.run() == 1
        assert pilot.exit_reason == "warmup_failed"
        assert not any(c.KIND == "takeoff" for _, c in rec.cmds)
    finally:
        pilot.close()
        for s in subs:
            s.undeclare()


def test_cuda_error_in_flight_hovers_with_an_event_then_flies_on(
    zenoh_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = zenoh_pair
    keys = Keyspace(vehicle="cudafail")
    rec = Recorder()
    subs = rec.attach(b, keys)
    vehicle = FakeVehicle(b, keys)
    depth = SimTruthBackend()
    depth.attach(a, keys.truth_depth())
    actor = FlakyActor()
    stop = threading.Event()
    pilot = Pilot(a, keys, depth, actor, PilotConfig(takeoff=True, vehicle_wait_s=20.0), stop=stop)
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(pilot.run()), daemon=True)
    th.start()
    try:
        assert wait_until(lambda: len(rec.motion_after(0)) >= 2, 30), "the pilot never flew"
        t = time.monotonic()
        actor.failing = True
        assert wait_until(lambda: rec.hover_event("device_error", t) is not None, 5)
        e = rec.hover_event("device_error", t)
        assert e is not None and CUDA_ERROR in e.text
        assert rec.stop_after(t)
        t_hold = time.monotonic()
        assert wait_until(lambda: time.monotonic() - t_hold > 1.0, 2)
        assert rec.motion_after(t_hold + 0.2) == [], "moved while the device was failing"
        assert th.is_alive(), "the pilot stopped on a CUDA error"
        actor.failing = False
        assert wait_until(lambda: rec.resumed_after(t), 10)
        t_res = time.monotonic()
        assert wait_until(lambda: len(rec.motion_after(t_res)) >= 1, 10)
    finally:
        stop.set()
        th.join(30)
        pilot.close()
        depth.close()
        vehicle.close()
        for s in subs:
            s.undeclare()
    assert result == [0]
    s = pilot.summary()
    assert s["frames"]["dropped_by_kind"].get("policy_device_error", 0) > 0
    assert "device_error" in {h["reason"] for h in s["holds"]}
