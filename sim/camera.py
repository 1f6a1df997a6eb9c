"""The Tello-like forward camera: field of view, pose, and depth linearised from the depth buffer.

Vertical field of view 56 degrees; at 4:3 the horizontal one is 2 atan(tan(28) * 4/3) = 70.7
degrees, the Tello's 70 x 56. Depth is the z-depth along the optical axis in metres (what a depth
camera reports), recovered from TinyRenderer's non-linear buffer with the near/far planes.
The near plane (5 cm) lies inside the vehicle's collision margin, so nothing the camera can be
in front of is ever clipped away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.camera import VFOV_DEG

#: Near and far clipping planes (m). Near < body half-length + margin (see sim.vehicle).
NEAR_M = 0.05
FAR_M = 100.0


@dataclass(frozen=True)
class CameraConfig:
    vfov_deg: float = VFOV_DEG
    near_m: float = NEAR_M
    far_m: float = FAR_M
    #: Camera position in the body frame (m, x forward, z up): the Tello's lens is at its nose.
    offset_m: tuple[float, float, float] = (0.05, 0.0, 0.0)
    #: Fixed camera pitch (deg, positive = up); the Tello's camera looks straight ahead.
    pitch_deg: float = 0.0


def view_matrix(
    eye: tuple[float, float, float], yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> list[float]:
    """Column-major 4x4 view matrix (OpenGL convention) for a camera looking along yaw/pitch.

    ``yaw_deg`` is clockwise seen from above (the Tello's sense) with 0 looking along +x.
    """
    psi = math.radians(-yaw_deg)
    th = math.radians(pitch_deg)
    f = np.array([math.cos(th) * math.cos(psi), math.cos(th) * math.sin(psi), math.sin(th)])
    up0 = np.array([0.0, 0.0, 1.0])
    s = np.cross(f, up0)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    if roll_deg:
        r = math.radians(roll_deg)
        s, u = s * math.cos(r) + u * math.sin(r), u * math.cos(r) - s * math.sin(r)
    e = np.asarray(eye, dtype=np.float64)
    m = np.array(
        [
            [s[0], s[1], s[2], -s @ e],
            [u[0], u[1], u[2], -u @ e],
            [-f[0], -f[1], -f[2], f @ e],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    return [float(v) for v in m.T.reshape(-1)]


def projection_matrix(width: int, height: int, cfg: CameraConfig) -> list[float]:
    """Column-major OpenGL perspective projection for the vertical FOV and this aspect ratio."""
    aspect = width / height
    f = 1.0 / math.tan(math.radians(cfg.vfov_deg) / 2)
    n, fa = cfg.near_m, cfg.far_m
    m = np.array(
        [
            [f / aspect, 0.0, 0.0, 0.0],
            [0.0, f, 0.0, 0.0],
            [0.0, 0.0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return [float(v) for v in m.T.reshape(-1)]


def hfov_deg(width: int, height: int, cfg: CameraConfig = CameraConfig()) -> float:
    return math.degrees(2 * math.atan(math.tan(math.radians(cfg.vfov_deg) / 2) * width / height))


def linearise_depth(buf: np.ndarray, cfg: CameraConfig, out: np.ndarray | None = None) -> np.ndarray:
    """Metric z-depth (m, float32) from the [0, 1] depth buffer."""
    n, f = np.float32(cfg.near_m), np.float32(cfg.far_m)
    b = np.asarray(buf, dtype=np.float32)
    if out is None:
        out = np.empty(b.shape, dtype=np.float32)
    np.multiply(b, f - n, out=out)
    np.subtract(f, out, out=out)
    np.divide(f * n, out, out=out)
    return out
