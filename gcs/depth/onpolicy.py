"""Frames from the pilot's own flights: the views the student is wrong on when it matters.

``gcs depth-train`` collects its frames from random starts and random moves. The pilot does not
fly like that: it runs along corridors and passes walls and columns close beside it, and there
the student reads near obstacles far (on the pilot's frames, 46 % of the pixels 0.5-1 m away are
read more than 1.5 times too far, against 11 % on the random frames; docs/results.md, session
17). :func:`collect_pilot` flies the shipped pilot (a policy, the reflex, on a metric student's
estimates, step mode) through ``meta`` layouts and keeps every decision's frame with the
simulator's true depth, as :func:`gcs.depth.data.collect_sim` keeps its frames: the states the
pilot visits, labelled by the simulator (DAgger's data, for the depth network).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gcs.depth.data import FrameSet, frame_sample
from shared.sim_env import ENV_ID, extras

log = logging.getLogger(__name__)

#: The first meta layout seed the pilot flies: clear of the layouts reflex settings are tuned
#: (2000-2039) and validated (1040-1119) on.
PILOT_SEED = 5000


def collect_pilot(
    frames: int,
    seed: int,
    *,
    policy: str | Path,
    student: str | Path,
    env_kwargs: dict[str, Any] | None = None,
    in_hw: tuple[int, int] = (96, 128),
    render_wh: tuple[int, int] = (320, 240),
    cap_m: float = 100.0,
    progress: Callable[[int], None] | None = None,
) -> FrameSet:
    """``frames`` pairs from the pilot's flights: run ``k`` flies layout ``seed + k`` from start
    pose ``k`` until a collision or ``cap_m``; every decision's frame is kept (moves and turns in
    place). The pilot sees ``student`` (a metric student file) through the camera JPEG, with the
    reflex's shipped settings."""
    import gymnasium as gym

    from gcs.depth import DepthOptions
    from gcs.evaluation.runner import _last_estimate, fly
    from gcs.pilot.reflex import KeepLast, Reflex, ReflexConfig, needs_metric
    from gcs.policy.files import load_policy
    from gcs.train.estimated import PilotView
    from shared.grid import ActionGrid

    pol = load_policy(str(policy))
    backend = DepthOptions(model=Path(student)).build("student", "cpu", metric=True)
    needs_metric(backend, f"student {student}")
    keep = KeepLast(backend)
    pv = PilotView(keep, render_wh, view=pol.view)
    kwargs = {"mode": "step", "max_steps": 1000, "view_version": pol.view.version, **(env_kwargs or {})}
    env = gym.make(ENV_ID, arena="meta", seed=seed, **kwargs)
    rgbs = np.empty((frames, *in_hw, 3), np.uint8)
    invs = np.empty((frames, in_hw[0] // 2, in_hw[1] // 2), np.float32)
    masks = np.empty(invs.shape, bool)
    depths = np.empty((frames, *in_hw), np.float16)
    n = 0

    class EnoughFramesError(Exception):
        """Enough frames: ends the run in progress."""

    def view(env: Any, obs: np.ndarray) -> np.ndarray:
        nonlocal n
        if n >= frames:
            raise EnoughFramesError
        rgb, depth = extras(env).render_rgbd(*render_wh)
        rgbs[n], invs[n], masks[n], depths[n] = frame_sample(rgb, depth, in_hw)
        n += 1
        if progress is not None:
            progress(1)
        return pv(rgb)

    reflex = Reflex(ReflexConfig(), ActionGrid())
    label = {"arena": "meta", "density": "medium", "policy": "pilot", "depth": "student", "mode": "step"}
    runs, crashes = 0, 0
    try:
        while n < frames:
            try:
                rec = fly(
                    env,
                    pol,
                    view,
                    seed=seed + runs,
                    start_index=runs,
                    cap_m=cap_m,
                    max_steps=1000,
                    label={**label, "run": runs},
                    reflex=reflex,
                    depth_of=functools.partial(_last_estimate, keep),
                )
                crashes += rec.collided
            except EnoughFramesError:
                pass
            runs += 1
    finally:
        env.close()
    log.info("pilot frames: %d from %d flights (%d ended in a collision)", n, runs, crashes)
    return FrameSet(rgbs, invs, masks, depths, "meta-pilot")
