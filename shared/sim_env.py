"""The simulator's Gymnasium env as the GCS uses it, declared once (``gcs`` never imports ``sim``).

The GCS trains, distils, evaluates and renders through ``gymnasium.make(ENV_ID, ...)`` only. What
it relies on beyond Gymnasium's API is declared here and nowhere else:

- the id :data:`ENV_ID` (``sim`` registers ``MavNav-v0`` when imported: the ``sim:`` prefix makes
  Gymnasium import it);
- the extras of ``env.unwrapped`` (:class:`MavNavExtras`): ``policy_settings()`` (what actions
  and views mean, ``shared.policy_settings``), ``render_rgbd(w, h)``, ``start_pose(i)``,
  ``arena_map()``, ``turn(yaw_deg)`` (a turn in place) and ``depth_m()``, reached through
  :func:`extras`, which says which one is missing;
- the ``info`` keys of each step (:class:`StepInfo`), read through :func:`pose_xy`.

``tests/sim/test_env_contract.py`` checks that ``sim.env.MavNavEnv`` provides all of it.
"""

from __future__ import annotations

from typing import Any, Protocol, TypedDict, runtime_checkable

import numpy as np

from shared.policy_settings import PolicySettings

#: The Gymnasium id of the simulator's env (``sim/__init__.py`` registers ``MavNav-v0``).
ENV_ID = "sim:MavNav-v0"
#: Its name inside the ``sim`` namespace, as ``sim`` registers it.
ENV_NAME = ENV_ID.split(":", 1)[1]


class Progress(TypedDict):
    max_reach_m: float
    area_m2: float


class StepInfo(TypedDict, total=False):
    """The ``info`` of ``reset`` and ``step`` (the keys the GCS reads; the env may add more)."""

    #: Where the vehicle is: x, y, z (m) and yaw (deg).
    pose: tuple[float, float, float, float]
    #: The horizontal length of the step just flown (m).
    step_m: float
    #: Path flown this episode, and up to the first collision (m, ``shared.msf``).
    distance_m: float
    safe_flight_m: float
    progress: Progress
    collided: bool
    steps: int
    arena: str
    #: The true-depth view, where an estimated-depth wrapper replaced the observation.
    truth_obs: np.ndarray


@runtime_checkable
class MavNavExtras(Protocol):
    """What the GCS calls on ``env.unwrapped`` beyond Gymnasium's API."""

    def policy_settings(self) -> PolicySettings: ...

    def render_rgbd(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and metric depth float32 (H, W, m) at the current pose."""
        ...

    def start_pose(self, index: int) -> Any:
        """The ``index``-th fixed start pose (``.x .y .z .yaw_deg``) of the current layout."""
        ...

    def arena_map(self, cell_m: float = 0.1) -> Any:
        """Top-down occupancy of the flight band and its extent, for plots."""
        ...

    def turn(self, yaw_deg: float) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Turn in place (positive = clockwise) and observe, as ``step`` returns: the pilot's reflex."""
        ...

    def depth_m(self) -> np.ndarray:
        """The metric depth float32 (H, W, m) of the last observation's frame."""
        ...


def extras(env: Any) -> MavNavExtras:
    """``env.unwrapped`` as :class:`MavNavExtras`, or a TypeError naming what it lacks."""
    inner = getattr(env, "unwrapped", env)
    missing = [
        m
        for m in ("policy_settings", "render_rgbd", "start_pose", "arena_map", "turn", "depth_m")
        if not callable(getattr(inner, m, None))
    ]
    if missing:
        spec = getattr(env, "spec", None)
        name = spec.id if spec is not None else type(inner).__name__
        raise TypeError(f"env {name} lacks {', '.join(missing)}: not the simulator's env ({ENV_ID})")
    return inner


def pose_xy(info: StepInfo | dict[str, Any]) -> tuple[float, float]:
    """The horizontal position (m) in a step's ``info``."""
    pose = info["pose"]
    return float(pose[0]), float(pose[1])
