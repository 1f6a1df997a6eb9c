"""What an evaluation flies (:class:`EvalSpec`): light (no gymnasium, no torch), so that
``gcs eval --help`` builds its flags from it without loading the simulator."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from gcs.assets import shipped_policy
from gcs.depth import DepthName
from gcs.pilot.reflex import ReflexConfig
from shared.camera import STREAM_JPEG_QUALITY
from shared.grid import ActionGrid
from shared.sim_env import ENV_ID

DEFAULT_ENV_ID = ENV_ID
BASELINES = ("random", "straight", "heuristic")


def default_policies() -> list[str]:
    """The shipped policy and the baselines: what ``gcs eval`` flies unless told otherwise."""
    return [str(shipped_policy()), *BASELINES]


@dataclass
class EvalSpec:
    """What to evaluate: arenas x policies, N runs each from the same seeded start poses.

    Also ``gcs eval``'s command line (its flags are these fields but ``arenas``, ``policies`` and
    ``device``: :mod:`gcs.commands.evaluate`).
    """

    #: (arena, density) pairs, each flown by every policy.
    arenas: list[tuple[str, str]] = field(default_factory=lambda: [("hallway", "medium")])
    #: Policy files or baseline names (random, straight, heuristic).
    policies: list[str] = field(default_factory=default_policies)
    #: Seeded runs per arena and policy (the paper's 10).
    runs: int = 10
    #: Base seed: run i uses seed + i and start pose i.
    seed: int = 0
    #: Distance cap per run (m).
    cap_m: float = 5000.0
    #: Motion mode.
    mode: Literal["step", "rc"] = "step"
    #: Depth backend: sim-truth is the simulator's own depth; the others turn the rendered frame
    #: into depth as the pilot does.
    depth: DepthName = "sim-truth"
    #: RGB render size for a depth backend other than sim-truth (WxH).
    frame_size: tuple[int, int] = (320, 240)
    #: JPEG quality of the rendered frame before a depth backend other than sim-truth, as the
    #: simulator's camera stream sends it (0: no JPEG).
    jpeg_quality: int | None = STREAM_JPEG_QUALITY
    #: Gymnasium env id.
    env_id: str = DEFAULT_ENV_ID
    #: Extra env kwargs (e.g. randomisation), as JSON on the command line.
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    #: Step limit per run.
    max_steps: int | None = field(
        default=None,
        metadata={"help_default": "from the cap; twice that with --reflex, whose turns fly nothing"},
    )
    #: Horizontal length of one step (m); the baselines fly it too.
    step_m: float | None = field(
        default=None,
        metadata={
            "metavar": "M",
            "help_default": "the step the learnt policies were trained with, all the same, else 0.4",
        },
    )
    #: Turn every start pose by this much (deg; 180 flies each start the other way round).
    start_yaw_offset_deg: float = field(
        default=0.0, metadata={"aliases": ("--start-yaw-offset",), "metavar": "DEG"}
    )
    #: Fly the pilot's reflex (``gcs.pilot.reflex``: no move into what the metric depth shows, a
    #: turn in place when every move is blocked), as ``gcs fly --reflex``; needs metric depth
    #: (sim-truth, or a metric student: the default student becomes the metric one).
    reflex: bool = False
    #: The reflex's settings (its own flags: ``--reflex-guard-m`` ..., ``gcs.pilot.reflex``).
    reflex_options: ReflexConfig = field(default_factory=ReflexConfig)
    #: Where learnt policies run (a resolved ``gcs.device`` string: ``cpu``, ``cuda:0``).
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.jpeg_quality == 0:  # the command line's "no JPEG"
            self.jpeg_quality = None

    def steps_limit(self) -> int:
        if self.max_steps:
            return self.max_steps
        # Every action flies one step_m horizontally: the cap is reached in cap/step_m steps (+ margin).
        step = self.step_m if self.step_m is not None else ActionGrid().step_m
        moves = math.ceil(self.cap_m / step * 1.2) + 10
        # The reflex's turn in place takes a step and flies nothing: as many steps again for its
        # turns, so that a run which turns still ends at its cap or a collision, not just short
        # of the cap (three recorded runs did before; docs/results.md, session 17).
        return 2 * moves if self.reflex else moves


__all__ = ["BASELINES", "DEFAULT_ENV_ID", "EvalSpec", "default_policies"]
