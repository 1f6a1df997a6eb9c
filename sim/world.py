"""The pybullet world of one arena: bodies for rendering, exact swept collision, the camera.

One pybullet client per world (``p.connect(p.DIRECT)``; every call passes ``physicsClientId``),
rendered with TinyRenderer on the CPU. Collision does not use pybullet: the arena is a set of
axis-aligned boxes, and a vehicle box moving along a segment hits a box exactly when the segment
hits the box grown by the vehicle's half extents (a Minkowski sum). A vectorised slab test over
all boxes costs tens of microseconds for a few hundred boxes and cannot tunnel through a thin
panel, whatever the step length (the segment is tested as a whole, not sampled).
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim import textures
from sim.arenas import ArenaSpec, Box
from sim.camera import CameraConfig, linearise_depth, projection_matrix, view_matrix

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer's light (direction towards the light, world frame) and shading coefficients."""

    direction: tuple[float, float, float] = (0.4, 0.3, 1.0)
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.45
    specular: float = 0.05

    @classmethod
    def random(cls, rng: np.random.Generator) -> Lighting:
        d = rng.normal(0.0, 1.0, 3)
        d[2] = abs(d[2]) + 0.5
        c = rng.uniform(0.8, 1.0, 3)
        return cls(
            (float(d[0]), float(d[1]), float(d[2])),
            (float(c[0]), float(c[1]), float(c[2])),
            float(rng.uniform(0.35, 0.75)),
            float(rng.uniform(0.25, 0.6)),
            float(rng.uniform(0.0, 0.15)),
        )


Faces = tuple[bool, bool, bool, bool, bool, bool]


def visible_faces(b: Box, spec: ArenaSpec) -> Faces:
    """Which faces (+x, -x, +y, -y, +z, -z) can ever be seen from inside the arena.

    TinyRenderer scans every triangle's screen bounding box, so a face spanning the view costs
    about 0.1 ms at 128x96 even when hidden: the floor box alone cost 1.2 ms. Faces flush with the
    floor, the ceiling or the outer boundary (and every face of the floor and ceiling slabs but
    the inner one) are left out of the mesh.
    """
    if b.kind == "floor":
        return (False, False, False, False, True, False)
    if b.kind == "ceiling":
        return (False, False, False, False, False, True)
    x0, x1, y0, y1 = spec.extent
    lo, hi = b.lo, b.hi
    e = 1e-6
    return (
        hi[0] < x1 - e,
        lo[0] > x0 + e,
        hi[1] < y1 - e,
        lo[1] > y0 + e,
        hi[2] < spec.height_m - e,
        lo[2] > e,
    )


def _box_mesh(
    half: tuple[float, float, float],
    tile_m: float,
    keep: Faces = (True,) * 6,
) -> tuple[list[list[float]], list[int], list[list[float]], list[list[float]]]:
    """A box as 4 vertices per kept face with UVs in metres / tile_m (textures tile at a fixed
    world scale)."""
    hx, hy, hz = half
    faces = (
        ((1, 0, 0), (0, 1, 0), (0, 0, 1), hx, hy, hz),
        ((-1, 0, 0), (0, -1, 0), (0, 0, 1), hx, hy, hz),
        ((0, 1, 0), (-1, 0, 0), (0, 0, 1), hy, hx, hz),
        ((0, -1, 0), (1, 0, 0), (0, 0, 1), hy, hx, hz),
        ((0, 0, 1), (1, 0, 0), (0, 1, 0), hz, hx, hy),
        ((0, 0, -1), (-1, 0, 0), (0, 1, 0), hz, hx, hy),
    )
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    normals: list[list[float]] = []
    idx: list[int] = []
    for (n, u, v, d, su, sv), k in zip(faces, keep, strict=True):
        if not k:
            continue
        base = len(verts)
        for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            verts.append([n[k] * d + u[k] * a * su + v[k] * b * sv for k in range(3)])
            normals.append([float(c) for c in n])
            uvs.append([(a + 1) * su / tile_m, (b + 1) * sv / tile_m])
        idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return verts, idx, uvs, normals


class World:
    """An arena in its own pybullet client. Rebuild with :meth:`build`; close with :meth:`close`."""

    def __init__(self, spec: ArenaSpec, camera: CameraConfig | None = None, texture_seed: int = 0) -> None:
        self.cid = p.connect(p.DIRECT)
        self.camera = camera or CameraConfig()
        self._texture_seed = texture_seed
        self._textures: list[int] = []
        self.bodies: list[int] = []
        self.spec = spec
        self.lighting = Lighting()
        self._proj: dict[tuple[int, int], list[float]] = {}
        self._depth_buf: dict[tuple[int, int], np.ndarray] = {}
        self._inflate = (0.0, 0.0, 0.0)
        self.build(spec)

    # ------------------------------------------------------------ building

    def build(self, spec: ArenaSpec) -> None:
        """Load ``spec``'s boxes (replacing the previous arena's, if any)."""
        if self.bodies:
            p.resetSimulation(physicsClientId=self.cid)
            self.bodies = []
        # Textures do not survive resetSimulation, so they are (re)loaded here; the PNGs are cached.
        self._textures = [
            p.loadTexture(str(f), physicsClientId=self.cid)
            for f in textures.texture_files(self._texture_seed)
        ]
        self.spec = spec
        meshes: dict[tuple[float, float, float, Faces], int] = {}
        # TinyRenderer depth-tests before shading, so what is drawn first should be what is
        # usually nearest: obstacles, then the outer walls, floor and ceiling last (-20 % time).
        rank = {"floor": 3, "ceiling": 2, "outer": 1}
        order = sorted(range(len(spec.boxes)), key=lambda i: rank.get(spec.boxes[i].kind, 0))
        bodies = [0] * len(spec.boxes)
        for idx in order:
            b = spec.boxes[idx]
            keep = visible_faces(b, spec)
            if not any(keep):
                keep = (True,) * 6  # pybullet wants a non-empty mesh
            key = (round(b.half[0], 4), round(b.half[1], 4), round(b.half[2], 4), keep)
            vis = meshes.get(key)
            if vis is None:
                v, i, uv, n = _box_mesh(b.half, textures.TILE_M, keep)
                vis = p.createVisualShape(
                    p.GEOM_MESH, vertices=v, indices=i, uvs=uv, normals=n, physicsClientId=self.cid
                )
                meshes[key] = vis
            bodies[idx] = p.createMultiBody(0, -1, vis, basePosition=list(b.centre), physicsClientId=self.cid)
        self.bodies = bodies
        self.apply_colours([b.colour for b in spec.boxes], [b.material for b in spec.boxes])
        self._lo = np.array([b.lo for b in spec.boxes], dtype=np.float64)
        self._hi = np.array([b.hi for b in spec.boxes], dtype=np.float64)
        self._floorish = np.array([b.kind == "floor" for b in spec.boxes])
        self.set_inflation(*self._inflate)

    def apply_colours(self, colours: list[tuple[float, float, float]], materials: list[int]) -> None:
        for body, c, m in zip(self.bodies, colours, materials, strict=True):
            p.changeVisualShape(
                body,
                -1,
                rgbaColor=[c[0], c[1], c[2], 1.0],
                textureUniqueId=self._textures[m % len(self._textures)],
                physicsClientId=self.cid,
            )

    def randomise_appearance(
        self, rng: np.random.Generator, colours: bool = True, lighting: bool = True
    ) -> None:
        """New tints, materials and light (domain randomisation); geometry is untouched."""
        if colours:
            n = len(self.bodies)
            cols = rng.uniform(0.3, 1.0, (n, 3))
            mats = rng.integers(0, len(self._textures), n)
            self.apply_colours([tuple(map(float, c)) for c in cols], [int(m) for m in mats])  # type: ignore[misc]
        if lighting:
            self.lighting = Lighting.random(rng)

    def close(self) -> None:
        if self.cid >= 0:
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self.cid)
            self.cid = -1

    # ------------------------------------------------------------ collision

    def set_inflation(self, x: float, y: float, z: float) -> None:
        """The vehicle's half extents (plus margin) by which every box is grown for sweeps."""
        self._inflate = (x, y, z)
        g = np.array(self._inflate)
        self._lo_g = self._lo - g
        self._hi_g = self._hi + g

    def sweep(
        self,
        p0: np.ndarray | tuple[float, float, float],
        p1: np.ndarray | tuple[float, float, float],
        ignore_floor: bool = False,
    ) -> float | None:
        """Fraction in [0, 1] of the segment p0 -> p1 at which the grown vehicle first touches a box.

        None when the whole segment is free. A start already inside a box gives 0.
        """
        a = np.asarray(p0, dtype=np.float64)
        d = np.asarray(p1, dtype=np.float64) - a
        # Slab test; a zero component becomes a huge inverse, which the min/max below handle.
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = (self._lo_g - a) * inv
        t2 = (self._hi_g - a) * inv
        tmin = np.minimum(t1, t2).max(axis=1)
        tmax = np.maximum(t1, t2).min(axis=1)
        hit = (tmin <= tmax) & (tmax >= 0.0) & (tmin <= 1.0)
        if ignore_floor:
            hit &= ~self._floorish
        if not hit.any():
            return None
        return float(max(0.0, tmin[hit].min()))

    def inside(self, pos: tuple[float, float, float]) -> bool:
        a = np.asarray(pos)
        return bool(((a >= self._lo_g) & (a <= self._hi_g)).all(axis=1).any())

    def ground_below(self, x: float, y: float, z: float) -> float:
        """Height (m) of the highest box top below (x, y, z): the floor or an obstacle."""
        m = (
            (self._lo[:, 0] <= x)
            & (x <= self._hi[:, 0])
            & (self._lo[:, 1] <= y)
            & (y <= self._hi[:, 1])
            & (self._hi[:, 2] <= z + 1e-6)
        )
        return float(self._hi[m, 2].max()) if m.any() else 0.0

    # ------------------------------------------------------------ camera

    def render_rgbd(
        self,
        pos: np.ndarray | Sequence[float],
        yaw_deg: float,
        width: int,
        height: int,
        pitch_deg: float = 0.0,
        roll_deg: float = 0.0,
        need_rgb: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and metric z-depth float32 (H, W) from the camera at a body pose.

        ``pos`` is the body centre; the camera sits at ``camera.offset_m`` in the body frame.
        The depth array is reused between calls of one size: copy it to keep it.
        """
        cfg = self.camera
        psi = math.radians(-yaw_deg)
        ox, oy, oz = cfg.offset_m
        eye = (
            pos[0] + ox * math.cos(psi) - oy * math.sin(psi),
            pos[1] + ox * math.sin(psi) + oy * math.cos(psi),
            # On the ground the lens is a few cm above the floor, not in its plane.
            max(float(pos[2]) + oz, 0.04),
        )
        size = (width, height)
        proj = self._proj.get(size)
        if proj is None:
            proj = self._proj[size] = projection_matrix(width, height, cfg)
            self._depth_buf[size] = np.empty((height, width), dtype=np.float32)
        light = self.lighting
        _, _, rgba, zbuf, _ = p.getCameraImage(
            width,
            height,
            view_matrix(eye, yaw_deg, pitch_deg + cfg.pitch_deg, roll_deg),
            proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            shadow=0,
            lightDirection=list(light.direction),
            lightColor=list(light.colour),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            physicsClientId=self.cid,
        )
        depth = linearise_depth(np.reshape(zbuf, (height, width)), cfg, out=self._depth_buf[size])
        rgb = (
            np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3]
            if need_rgb
            else np.empty((0, 0, 3), np.uint8)
        )
        return rgb, depth


def box_overlaps(box: Box, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> bool:
    blo, bhi = box.lo, box.hi
    return all(blo[k] < hi[k] and lo[k] < bhi[k] for k in range(3))
