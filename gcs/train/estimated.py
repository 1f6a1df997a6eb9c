"""The simulator seen through the pilot's eyes: rendered RGB -> camera JPEG -> depth backend -> view.

The policy flies on estimated depth, never on the simulator's: so training, distillation and
evaluation on estimated depth must give it the view ``gcs fly`` would make. :class:`PilotView` is
that path for one rendered frame: it encodes the frame as the simulator's camera stream does
(``shared.camera.encode_jpeg`` at the stream's quality, 85 by default, 320x240 by default) and
hands the bytes to :func:`gcs.pilot.pipeline.frame_view`, the pilot's own decode -> depth -> view
function (tested equal to ``Pipeline.decide``'s view for the same frame).

:class:`EstimatedDepthEnv` wraps a ``sim:MavNav-v0`` env (made through the registry; this package
never imports ``sim``) so that its observation is that view, ``(1, 128, 128)`` uint8 like the
env's own. The env's own observation (the view of the simulator's metric depth) moves to
``info["truth_obs"]``: a privileged teacher acts on it (``gcs.train.dagger``).

The wrapper lives on the gcs side because the estimator does: a remote ``sim worker`` only ships
what the env renders, and the trainer side applies the estimator.
"""

from __future__ import annotations

import logging
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from gcs.pilot.pipeline import Depth, frame_view, view_of_rgb
from shared.camera import encode_jpeg
from shared.messages import DropCounter

log = logging.getLogger(__name__)

#: The simulator's camera stream defaults (``python -m sim``: ``--camera-size 320x240``,
#: ``--jpeg-quality 85``): what the pilot sees when it flies the simulator.
PILOT_FRAME_SIZE = (320, 240)
PILOT_JPEG_QUALITY = 85


class EstimatorFailedError(RuntimeError):
    """The depth backend could not turn a rendered frame into a view (the pilot would drop it)."""


class PilotView:
    """One rendered RGB frame -> the pilot's view (uint8 (128, 128)), through the camera JPEG.

    ``jpeg_quality=None`` skips the JPEG round trip (the cheaper path, for measuring how much the
    codec changes the view); the pilot always sees a JPEG.
    """

    def __init__(
        self,
        depth: Depth,
        frame_size: tuple[int, int] = PILOT_FRAME_SIZE,
        jpeg_quality: int | None = PILOT_JPEG_QUALITY,
    ) -> None:
        if jpeg_quality is not None and not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100 or None, got {jpeg_quality}")
        self.depth = depth
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.jpeg_quality = jpeg_quality
        self.drops = DropCounter("estimated views", log)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        if self.jpeg_quality is None:
            return view_of_rgb(rgb, self.depth)
        made = frame_view(encode_jpeg(rgb, self.jpeg_quality), None, self.depth, self.drops)
        if made is None:
            raise EstimatorFailedError(
                f"depth backend {getattr(self.depth, 'name', '?')} gave no view: {self.drops.counts}"
            )
        return made[0]

    def render(self, env: gym.Env[Any, Any]) -> np.ndarray:
        """The pilot's view at the env's current pose (renders RGB at :attr:`frame_size`)."""
        rgb, _ = env.unwrapped.render_rgbd(*self.frame_size)  # type: ignore[attr-defined]
        return self(rgb)


class EstimatedDepthEnv(gym.Wrapper[np.ndarray, Any, np.ndarray, Any]):
    """Observation = the pilot's view of the rendered frame; ``info["truth_obs"]`` = the env's own."""

    def __init__(self, env: gym.Env[np.ndarray, Any], view: PilotView) -> None:
        super().__init__(env)
        if getattr(env.unwrapped, "obs_kind", "depth") != "depth":
            raise ValueError("EstimatedDepthEnv wraps an env made with obs='depth'")
        self.view = view
        self.observation_space = gym.spaces.Box(0, 255, (1, 128, 128), dtype=np.uint8)

    def _swap(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
        info = dict(info)
        info["truth_obs"] = obs
        return self.view.render(self.env)[None], info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._swap(obs, info)

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        view, info = self._swap(obs, info)
        return view, reward, terminated, truncated, info
