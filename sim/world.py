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
import os
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from sim import textures
from sim.arenas import ArenaSpec, Box, split_lengths
from sim.camera import CameraConfig, linearise_depth, projection_matrix, view_matrix

log = logging.getLogger(__name__)


def _quiet_import_pybullet() -> ModuleType:
    """``import pybullet`` without the build-time line its C module writes to stderr.

    That line came before every one-line refusal a person reads (``gcs train --arena halway``).
    Only fd 2 is muted, and only for the import (at start-up, before any thread logs); an
    import error still raises as usual.
    """
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to mute (a process started with fd 2 closed)
        import pybullet

        return pybullet
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet

        return pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


p = _quiet_import_pybullet()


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


#: Tiled arenas (``spec.tiled``) split each box along its longest horizontal side into pieces of
#: these lengths (m), so a few hundred meshes serve every layout (see :meth:`World.build`).
PIECES_M = (8.0, 4.0, 2.0, 1.0, 0.5, 0.25)
#: Floor and ceiling of a tiled arena: one fixed slab, larger than any layout, half extents (m).
SLAB_HALF_M = 25.0
_PARK = (0.0, 0.0, -1000.0)
_NO_TURN = (0.0, 0.0, 0.0, 1.0)

MeshKey = tuple[float, float, float, Faces]


def render_pieces(
    b: Box, spec: ArenaSpec
) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(centre, half extents) of the meshes that draw box ``b``: the box itself, or for a tiled
    spec its split into catalogue lengths (the floor and ceiling: one fixed slab)."""
    if not spec.tiled:
        return [(b.centre, b.half)]
    if b.kind in ("floor", "ceiling"):
        return [(b.centre, (SLAB_HALF_M, SLAB_HALF_M, b.half[2]))]
    axis = 0 if b.half[0] >= b.half[1] else 1
    parts = split_lengths(2 * b.half[axis], PIECES_M)
    if parts is None or len(parts) == 1:
        return [(b.centre, b.half)]
    out = []
    a = b.centre[axis] - b.half[axis]
    for length in parts:
        c = list(b.centre)
        h = list(b.half)
        c[axis] = a + length / 2
        h[axis] = length / 2
        out.append(((c[0], c[1], c[2]), (h[0], h[1], h[2])))
        a += length
    return out


class World:
    """An arena in its own pybullet client. Rebuild with :meth:`build`; close with :meth:`close`.

    pybullet never frees the vertex data of a mesh visual shape (about 0.5 KB per vertex, even
    after ``resetSimulation`` or a new client), so meshes are created once per size and kept,
    and bodies are moved rather than rebuilt: a new layout reuses parked bodies of the same mesh.
    A tiled spec (``meta``) quantises its sizes so the set of meshes stays small for ever (about
    120), and the pool of bodies stops growing once it covers the layouts drawn (about 800).
    """

    def __init__(self, spec: ArenaSpec, camera: CameraConfig | None = None, texture_seed: int = 0) -> None:
        self.cid = p.connect(p.DIRECT)
        self.camera = camera or CameraConfig()
        # Loaded once: textures, like meshes, are never reset in this client.
        self._textures = [
            p.loadTexture(str(f), physicsClientId=self.cid) for f in textures.texture_files(texture_seed)
        ]
        #: Body ids drawing each box of the spec, in spec order.
        self.box_bodies: list[list[int]] = []
        self._meshes: dict[MeshKey, int] = {}
        self._body_key: dict[int, MeshKey] = {}
        self._parked: dict[MeshKey, list[int]] = {}
        self._transient: set[int] = set()
        self.spec = spec
        self.lighting = Lighting()
        self._proj: dict[tuple[int, int], list[float]] = {}
        self._depth_buf: dict[tuple[int, int], np.ndarray] = {}
        self._inflate = (0.0, 0.0, 0.0)
        self.build(spec)

    @property
    def bodies(self) -> list[int]:
        return [b for ids in self.box_bodies for b in ids]

    @property
    def mesh_count(self) -> int:
        """Distinct meshes created in this client so far (each costs memory for good)."""
        return len(self._meshes)

    # ------------------------------------------------------------ building

    def _mesh(self, key: MeshKey) -> int:
        vis = self._meshes.get(key)
        if vis is None:
            v, i, uv, n = _box_mesh(key[:3], textures.TILE_M, key[3])
            vis = p.createVisualShape(
                p.GEOM_MESH, vertices=v, indices=i, uvs=uv, normals=n, physicsClientId=self.cid
            )
            self._meshes[key] = vis
        return vis

    def _body(self, key: MeshKey, centre: tuple[float, float, float]) -> int:
        parked = self._parked.get(key)
        if parked:
            body = parked.pop()
            p.resetBasePositionAndOrientation(body, list(centre), _NO_TURN, physicsClientId=self.cid)
            return body
        body = p.createMultiBody(0, -1, self._mesh(key), basePosition=list(centre), physicsClientId=self.cid)
        self._body_key[body] = key
        return body

    def _park_all(self) -> None:
        # Parked bodies are made fully transparent, which TinyRenderer skips at no cost (a parked
        # opaque body still costs ~2.7 us per frame); removing bodies instead would leak memory.
        for body in self.bodies:
            if body in self._transient:
                p.removeBody(body, physicsClientId=self.cid)
                self._transient.discard(body)
                self._body_key.pop(body, None)
                continue
            p.resetBasePositionAndOrientation(body, _PARK, _NO_TURN, physicsClientId=self.cid)
            p.changeVisualShape(body, -1, rgbaColor=[1.0, 1.0, 1.0, 0.0], physicsClientId=self.cid)
            self._parked.setdefault(self._body_key[body], []).append(body)
        self.box_bodies = []

    def build(self, spec: ArenaSpec) -> None:
        """Show ``spec``'s boxes (replacing the previous arena's: its bodies are parked for reuse)."""
        self._park_all()
        self.spec = spec
        # TinyRenderer depth-tests before shading, so what is drawn first should be what is
        # usually nearest: obstacles, then the outer walls, floor and ceiling last (-20 % time).
        rank = {"floor": 3, "ceiling": 2, "outer": 1}
        order = sorted(range(len(spec.boxes)), key=lambda i: rank.get(spec.boxes[i].kind, 0))
        box_bodies: list[list[int]] = [[] for _ in spec.boxes]
        for idx in order:
            b = spec.boxes[idx]
            # The floor and ceiling cover most of every frame: they must be drawn after the rest
            # (the newest bodies), so in a tiled arena they are re-created on every build (two
            # bodies, about 1 KB that pybullet never frees) instead of reused from the pool.
            transient = spec.tiled and b.kind in ("floor", "ceiling")
            for centre, half in render_pieces(b, spec):
                # Tiled pieces keep all faces: fewer distinct meshes beat the small culling gain.
                keep = (
                    visible_faces(Box(centre, half, b.kind), spec)
                    if not spec.tiled or b.kind in ("floor", "ceiling")
                    else (True,) * 6
                )
                if not any(keep):
                    keep = (True,) * 6  # pybullet wants a non-empty mesh
                key = (round(half[0], 4), round(half[1], 4), round(half[2], 4), keep)
                if transient:
                    body = p.createMultiBody(
                        0, -1, self._mesh(key), basePosition=list(centre), physicsClientId=self.cid
                    )
                    self._body_key[body] = key
                    self._transient.add(body)
                else:
                    body = self._body(key, centre)
                box_bodies[idx].append(body)
        self.box_bodies = box_bodies
        self.apply_colours([b.colour for b in spec.boxes], [b.material for b in spec.boxes])
        self._lo = np.array([b.lo for b in spec.boxes], dtype=np.float64)
        self._hi = np.array([b.hi for b in spec.boxes], dtype=np.float64)
        self._floorish = np.array([b.kind == "floor" for b in spec.boxes])
        self.set_inflation(*self._inflate)

    def apply_colours(self, colours: list[tuple[float, float, float]], materials: list[int]) -> None:
        """One tint and material per spec box (all its pieces)."""
        for ids, c, m in zip(self.box_bodies, colours, materials, strict=True):
            for body in ids:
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
            n = len(self.box_bodies)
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

    def nearest_obstacle(self, pos: np.ndarray | Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The point of the nearest box but the floor to ``pos`` (on its surface, or ``pos`` itself
        inside one) and that box's size (x, y, z), in metres: what a collision at ``pos`` hit."""
        a = np.asarray(pos, dtype=np.float64)
        near = np.clip(a, self._lo, self._hi)
        dist = np.linalg.norm(near - a, axis=1)
        dist[self._floorish] = np.inf
        i = int(np.argmin(dist))
        return near[i], self._hi[i] - self._lo[i]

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
