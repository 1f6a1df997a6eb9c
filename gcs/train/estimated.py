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

The wrapper lives on the gcs side because the estimator does. Remote ``sim worker`` processes
ship their camera frames as JPEGs instead (``shared.trainproto``'s frames) and the trainer side
applies the estimator to each (:class:`FrameToView`, :func:`remote_estimator`).
"""

from __future__ import annotations

import logging
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from gcs.pilot.pipeline import Depth, frame_view, view_of_rgb
from shared.camera import STREAM_JPEG_QUALITY, encode_jpeg
from shared.messages import DropCounter
from shared.sim_env import extras
from shared.trainproto import FrameRequest
from shared.view import DEFAULT_CONTRACT, ViewContract, check_view_source

log = logging.getLogger(__name__)

#: The simulator's camera stream size (``python -m sim --camera-size 320x240``; its JPEG quality is
#: ``shared.camera.STREAM_JPEG_QUALITY``): what the pilot sees when it flies the simulator.
PILOT_FRAME_SIZE = (320, 240)


class EstimatorFailedError(RuntimeError):
    """The depth backend could not turn a rendered frame into a view (the pilot would drop it)."""


class FrameToView:
    """A camera JPEG shipped by a remote worker -> the pilot's view (uint8 (128, 128)), trainer side.

    The worker encoded the frame as the simulator's camera stream does; this hands the bytes to
    the pilot's own :func:`gcs.pilot.pipeline.frame_view`, as :class:`PilotView` does locally.
    """

    def __init__(
        self, depth: Depth, view: ViewContract = DEFAULT_CONTRACT, what: str = "a worker's frame"
    ) -> None:
        self.depth = depth
        #: What the frames are, for the failure message ("a worker's frame", "a rendered frame").
        self.what = what
        self.drops = DropCounter("estimated frames", log)
        self.view = DEFAULT_CONTRACT
        self.use_view(view)

    def use_view(self, view: ViewContract) -> None:
        """Make views of contract ``view`` (the workers' env's); refused if the depth cannot."""
        check_view_source(view, self.depth.kind, f"depth backend {getattr(self.depth, 'name', '?')!r}")
        self.view = view

    def __call__(self, jpeg: bytes) -> np.ndarray:
        made = frame_view(jpeg, None, self.depth, self.drops, view=self.view)
        if made is None:
            raise EstimatorFailedError(
                f"depth backend {getattr(self.depth, 'name', '?')} gave no view of {self.what}: "
                f"{self.drops.counts}"
            )
        return made[0]


class PilotView:
    """One rendered RGB frame -> the pilot's view (uint8 (128, 128)), through the camera JPEG.

    ``jpeg_quality=None`` skips the JPEG round trip (the cheaper path, for measuring how much the
    codec changes the view); the pilot always sees a JPEG.
    """

    def __init__(
        self,
        depth: Depth,
        frame_size: tuple[int, int] = PILOT_FRAME_SIZE,
        jpeg_quality: int | None = STREAM_JPEG_QUALITY,
        view: ViewContract = DEFAULT_CONTRACT,
    ) -> None:
        if jpeg_quality is not None and not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100 or None, got {jpeg_quality}")
        # The JPEG path is the remote workers' one: the same bytes a worker would ship.
        self.jpeg_view = FrameToView(depth, view, "a rendered frame")
        self.depth = depth
        self.view = view
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.jpeg_quality = jpeg_quality

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        if self.jpeg_quality is None:
            return view_of_rgb(rgb, self.depth, self.view)
        return self.jpeg_view(encode_jpeg(rgb, self.jpeg_quality))

    def render(self, env: gym.Env[Any, Any]) -> np.ndarray:
        """The pilot's view at the env's current pose (renders RGB at :attr:`frame_size`)."""
        rgb, _ = extras(env).render_rgbd(*self.frame_size)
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


#: Keys of an estimator spec (``TrainConfig.estimator``, :func:`make_estimated_env`) and their defaults.
ESTIMATOR_DEFAULTS: dict[str, Any] = {
    "depth": "student",
    "model": None,
    "engine": "onnxruntime",
    "frame_size": list(PILOT_FRAME_SIZE),
    "jpeg_quality": STREAM_JPEG_QUALITY,
}


def check_estimator_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """The spec with its defaults filled in; ValueError naming what is wrong (before any worker starts)."""
    unknown = sorted(set(spec) - set(ESTIMATOR_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown estimator keys {unknown}; known: {sorted(ESTIMATOR_DEFAULTS)}")
    out = {**ESTIMATOR_DEFAULTS, **spec}
    from gcs.depth import BACKENDS

    if out["depth"] not in BACKENDS or out["depth"] == "sim-truth":
        raise ValueError(f"estimator depth must be one of {[b for b in BACKENDS if b != 'sim-truth']}")
    fs = out["frame_size"]
    if not (isinstance(fs, list | tuple) and len(fs) == 2 and all(isinstance(v, int) and v > 0 for v in fs)):
        raise ValueError(f"estimator frame_size must be [width, height], got {fs!r}")
    q = out["jpeg_quality"]
    if q is not None and not (isinstance(q, int) and 1 <= q <= 100):
        raise ValueError(f"estimator jpeg_quality must be 1..100 or null, got {q!r}")
    return out


def _backend(s: dict[str, Any]) -> Depth:
    from gcs.depth import make_backend

    opts: dict[str, Any] = {"threads": 1}
    if s["depth"] == "student":
        opts["engine"] = s["engine"]
    return make_backend(s["depth"], s["model"], **opts)


def remote_estimator(spec: dict[str, Any]) -> tuple[FrameRequest, FrameToView]:
    """What remote workers are asked to ship, and the trainer-side frame -> view of ``spec``."""
    s = check_estimator_spec(spec)
    if s["jpeg_quality"] is None:
        raise ValueError(
            "remote workers ship JPEG frames: the estimator's jpeg_quality must be 1..100 "
            "(null, no JPEG, exists for local workers only)"
        )
    w, h = s["frame_size"]
    return FrameRequest(int(w), int(h), int(s["jpeg_quality"])), FrameToView(_backend(s))


def make_estimated_env(env: gym.Env[np.ndarray, Any], spec: dict[str, Any]) -> EstimatedDepthEnv:
    """Wrap ``env`` so it observes the pilot's view through the estimator ``spec`` describes."""
    s = check_estimator_spec(spec)
    depth = _backend(s)
    # The view the env's contract names (what a policy trained on the wrapped env is stamped with).
    from gcs.policy.files import env_policy_settings

    view = env_policy_settings(env).view
    return EstimatedDepthEnv(env, PilotView(depth, tuple(s["frame_size"]), s["jpeg_quality"], view))
