"""Frames for the student: simulator RGB/metric-depth pairs, camera-pipeline faithful.

Each simulator frame is rendered at the published stream's size (320x240 by default), passed
through the same JPEG round trip as the camera stream, and squashed to the student's input
(area averaging, like the real 960x720 -> 128x96 path). Targets are inverse depth (1/m),
area-averaged to the student's output resolution, with a validity mask.

The simulator is reached only through ``gymnasium.make("sim:MavNav-v0", ...)`` and the env's
``render_rgbd(width, height) -> (rgb uint8, depth_m float32)``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from shared.camera import STREAM_JPEG_QUALITY, decode_jpeg, encode_jpeg
from shared.sim_env import ENV_ID, extras

log = logging.getLogger(__name__)

#: Depth beyond this (m) counts as "no return" (sky, the far plane): not used as a target.
MAX_VALID_M = 30.0
MIN_VALID_M = 0.05


@dataclass
class FrameSet:
    """RGB inputs (N, h, w, 3) uint8; inverse-depth targets (N, h/2, w/2) float32 and masks;
    metric depth at input resolution (N, h, w) float16 for evaluation."""

    rgb: np.ndarray
    inv: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    arena: str = ""

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    @staticmethod
    def concat(sets: list[FrameSet]) -> FrameSet:
        return FrameSet(
            np.concatenate([s.rgb for s in sets]),
            np.concatenate([s.inv for s in sets]),
            np.concatenate([s.mask for s in sets]),
            np.concatenate([s.depth for s in sets]),
            "+".join(sorted({s.arena for s in sets})),
        )

    def save(self, path: str) -> None:
        np.savez_compressed(
            path, rgb=self.rgb, inv=self.inv, mask=self.mask, depth=self.depth, arena=self.arena
        )

    @classmethod
    def load(cls, path: str) -> FrameSet:
        z = np.load(path, allow_pickle=False)
        return cls(z["rgb"], z["inv"], z["mask"], z["depth"], str(z["arena"]))


def inverse_target(depth_m: np.ndarray, out_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(inverse depth 1/m, valid mask) at ``out_hw``, area-averaged over valid pixels."""
    valid = np.isfinite(depth_m) & (depth_m > MIN_VALID_M) & (depth_m < MAX_VALID_M)
    inv = np.where(valid, 1.0 / np.maximum(depth_m, MIN_VALID_M), 0.0).astype(np.float32)
    h, w = out_hw
    s_inv = cv2.resize(inv, (w, h), interpolation=cv2.INTER_AREA)
    s_val = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    good = s_val > 0.5
    return np.where(good, s_inv / np.maximum(s_val, 1e-6), 0.0).astype(np.float32), good


def metric_at(depth_m: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Metric depth resized through inverse depth (so edges average like the image does)."""
    inv, good = inverse_target(depth_m, hw)
    return np.where(good, 1.0 / np.maximum(inv, 1e-6), np.inf).astype(np.float16)


def camera_pipeline(
    rgb: np.ndarray, in_hw: tuple[int, int], jpeg_quality: int = STREAM_JPEG_QUALITY
) -> np.ndarray:
    """What the GCS sees: JPEG round trip at stream size, then squashed to the network input."""
    img = decode_jpeg(encode_jpeg(np.ascontiguousarray(rgb), jpeg_quality))
    h, w = in_hw
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def frame_sample(
    rgb: np.ndarray, depth_m: np.ndarray, in_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One rendered frame as a training sample: (network input RGB, inverse-depth target at half
    the input size, its mask, metric depth at the input size for evaluation)."""
    inv, mask = inverse_target(depth_m, (in_hw[0] // 2, in_hw[1] // 2))
    return camera_pipeline(rgb, in_hw), inv, mask, metric_at(depth_m, in_hw)


def collect_sim(
    arena: str,
    frames: int,
    seed: int,
    in_hw: tuple[int, int] = (96, 128),
    render_wh: tuple[int, int] = (320, 240),
    steps_per_episode: int = 12,
    env_kwargs: dict[str, Any] | None = None,
    progress: Callable[[int], None] | None = None,
) -> FrameSet:
    """``frames`` pairs from the simulator's ``arena``: random starts, then random actions.

    Random actions from each start reach walls, doorways and collisions, so near geometry (what
    matters for flying) is well represented, not only the clear views at start poses.
    """
    import gymnasium as gym

    env = gym.make(ENV_ID, arena=arena, **(env_kwargs or {}))
    env.action_space.seed(seed)
    out_hw = (in_hw[0] // 2, in_hw[1] // 2)
    rgbs = np.empty((frames, *in_hw, 3), np.uint8)
    invs = np.empty((frames, *out_hw), np.float32)
    masks = np.empty((frames, *out_hw), bool)
    depths = np.empty((frames, *in_hw), np.float16)
    n = 0
    episode = 0
    try:
        while n < frames:
            env.reset(seed=seed * 100_003 + episode)
            episode += 1
            for _ in range(steps_per_episode):
                rgb, depth = extras(env).render_rgbd(render_wh[0], render_wh[1])
                rgbs[n], invs[n], masks[n], depths[n] = frame_sample(rgb, depth, in_hw)
                n += 1
                if progress is not None:
                    progress(1)
                if n >= frames:
                    break
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    break
    finally:
        env.close()
    return FrameSet(rgbs, invs, masks, depths, arena)
