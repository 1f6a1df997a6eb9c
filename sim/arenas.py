"""Arenas as data: every arena is a list of axis-aligned boxes built from a small config.

World frame: metres, x east, y north, z up, floor at z = 0. An arena is fully described by its
:class:`ArenaSpec` (boxes, bounds, flight band), which can be written to and read from JSON
(``spec.to_json()``, ``ArenaSpec.from_json``); the builders below only turn a config dataclass
and a seed into that list. Four arenas:

- ``hallway``: a closed double loop of corridors round a building floor, with doorways and pillars.
- ``testbed``: the paper's 30 x 30 x 8 m hall with boxes, columns and hanging panels
  (density ``low``, ``medium``, ``high``).
- ``warehouse``: shelf rows with aisles and cross-aisles.
- ``meta``: procedural rooms, doors and clutter from a seed (the training distribution).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal, get_args

import numpy as np

from shared.grid import HEIGHT_MAX_CM, HEIGHT_MIN_CM

ArenaName = Literal["hallway", "testbed", "warehouse", "meta"]
Density = Literal["low", "medium", "high"]
# The names from the Literals: the CLI's choices (a Literal field) and these cannot drift apart.
ARENAS: tuple[str, ...] = get_args(ArenaName)
DENSITIES: tuple[str, ...] = get_args(Density)

#: Material index -> texture name index in sim.textures.NAMES (kept here as plain ints: data).
MAT_NOISE, MAT_BRICKS, MAT_PLANKS, MAT_TILES, MAT_STRIPES, MAT_CONCRETE, MAT_CHECKER, MAT_PANELS = range(8)


@dataclass(frozen=True)
class Box:
    """A static axis-aligned box: centre and half extents (m), a material and an RGB tint."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    kind: str = "wall"
    material: int = MAT_CONCRETE
    colour: tuple[float, float, float] = (0.8, 0.8, 0.8)

    @property
    def lo(self) -> tuple[float, float, float]:
        return (self.centre[0] - self.half[0], self.centre[1] - self.half[1], self.centre[2] - self.half[2])

    @property
    def hi(self) -> tuple[float, float, float]:
        return (self.centre[0] + self.half[0], self.centre[1] + self.half[1], self.centre[2] + self.half[2])


def box_from_bounds(
    lo: tuple[float, float, float],
    hi: tuple[float, float, float],
    kind: str = "wall",
    material: int = MAT_CONCRETE,
    colour: tuple[float, float, float] = (0.8, 0.8, 0.8),
) -> Box:
    c = tuple((a + b) / 2 for a, b in zip(lo, hi, strict=True))
    h = tuple(abs(b - a) / 2 for a, b in zip(lo, hi, strict=True))
    return Box(c, h, kind, material, colour)  # type: ignore[arg-type]


@dataclass
class ArenaSpec:
    """Everything the world, the maps and the start poses need to know about one arena."""

    name: str
    #: Horizontal bounds (xmin, xmax, ymin, ymax) of the flyable region, m.
    extent: tuple[float, float, float, float]
    height_m: float
    boxes: list[Box]
    #: Free-form numbers for the docs (corridor widths, densities...).
    notes: dict[str, float] = field(default_factory=dict)
    #: Flight band used for maps and start poses (m above the floor).
    band_m: tuple[float, float] = (HEIGHT_MIN_CM / 100.0, HEIGHT_MAX_CM / 100.0)
    #: Sizes are quantised (meta): the renderer splits boxes into a fixed catalogue of meshes.
    tiled: bool = False

    @property
    def obstacles(self) -> list[Box]:
        """Boxes that are not the enclosing floor, ceiling or outer walls."""
        return [b for b in self.boxes if b.kind not in ("floor", "ceiling", "outer")]

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> ArenaSpec:
        d = json.loads(text)
        d["boxes"] = [
            Box(tuple(b["centre"]), tuple(b["half"]), b["kind"], b["material"], tuple(b["colour"]))
            for b in d["boxes"]
        ]
        d["extent"] = tuple(d["extent"])
        d["band_m"] = tuple(d["band_m"])
        return cls(**d)


# ---------------------------------------------------------------- shell (floor, ceiling, outer walls)

WALL_T = 0.2


def _shell(
    x0: float, x1: float, y0: float, y1: float, h: float, wall_mat: int, colour: tuple[float, float, float]
) -> list[Box]:
    t = WALL_T
    return [
        box_from_bounds((x0 - t, y0 - t, -t), (x1 + t, y1 + t, 0.0), "floor", MAT_TILES, (0.75, 0.72, 0.65)),
        box_from_bounds(
            (x0 - t, y0 - t, h), (x1 + t, y1 + t, h + t), "ceiling", MAT_PANELS, (0.9, 0.9, 0.92)
        ),
        box_from_bounds((x0 - t, y0 - t, 0.0), (x1 + t, y0, h), "outer", wall_mat, colour),
        box_from_bounds((x0 - t, y1, 0.0), (x1 + t, y1 + t, h), "outer", wall_mat, colour),
        box_from_bounds((x0 - t, y0, 0.0), (x0, y1, h), "outer", wall_mat, colour),
        box_from_bounds((x1, y0, 0.0), (x1 + t, y1, h), "outer", wall_mat, colour),
    ]


def _colour(rng: np.random.Generator, lo: float = 0.35, hi: float = 0.95) -> tuple[float, float, float]:
    c = rng.uniform(lo, hi, 3)
    return (float(c[0]), float(c[1]), float(c[2]))


# ---------------------------------------------------------------- hallway


@dataclass(frozen=True)
class HallwayConfig:
    """A building floor: outer walls, two inner blocks, so corridors form a double loop."""

    length_m: float = 44.0
    width_m: float = 26.0
    corridor_m: float = 2.8
    height_m: float = 3.0
    #: Doorways: a partition across the corridor with a central opening, every this many metres.
    door_every_m: float = 16.0
    door_opening_m: float = 1.9
    lintel_m: float = 2.5
    #: Pillars against alternate walls, protruding into the corridor.
    pillar_every_m: float = 6.0
    pillar_m: float = 0.35


def build_hallway(cfg: HallwayConfig = HallwayConfig(), seed: int = 0) -> ArenaSpec:
    rng = np.random.default_rng(seed)
    lx, wy, c, h = cfg.length_m, cfg.width_m, cfg.corridor_m, cfg.height_m
    boxes = _shell(0.0, lx, 0.0, wy, h, MAT_BRICKS, (0.85, 0.75, 0.65))
    # Two inner blocks separated by a cross corridor in the middle.
    xm = lx / 2
    blocks = [(c, xm - c / 2, c, wy - c), (xm + c / 2, lx - c, c, wy - c)]
    for x0, x1, y0, y1 in blocks:
        boxes.append(box_from_bounds((x0, y0, 0.0), (x1, y1, h), "wall", MAT_PLANKS, _colour(rng, 0.5, 0.9)))
    # Corridor centre lines as segments (axis, fixed coordinate, from, to) for doors and pillars.
    corridors: list[tuple[str, float, float, float, float, float]] = [
        # (axis along, const coordinate, start, end, wall_lo, wall_hi)
        ("x", c / 2, c, lx - c, 0.0, c),
        ("x", wy - c / 2, c, lx - c, wy - c, wy),
        ("y", c / 2, c, wy - c, 0.0, c),
        ("y", lx - c / 2, c, wy - c, lx - c, lx),
        ("y", xm, c, wy - c, xm - c / 2, xm + c / 2),
    ]
    p = cfg.pillar_m
    n_doors = n_pillars = 0
    for axis, _const, a0, a1, w0, w1 in corridors:
        length = a1 - a0
        # Doorways: two stubs leaving a central opening, and a lintel above it.
        k = max(1, int(length // cfg.door_every_m))
        for i in range(k):
            s = a0 + length * (i + 0.5) / k
            o0 = (w0 + w1) / 2 - cfg.door_opening_m / 2
            o1 = (w0 + w1) / 2 + cfg.door_opening_m / 2
            for lo_w, hi_w in ((w0, o0), (o1, w1)):
                boxes.append(
                    _along(axis, s - 0.1, s + 0.1, lo_w, hi_w, 0.0, h, "door", MAT_PANELS, (0.6, 0.5, 0.4))
                )
            boxes.append(
                _along(axis, s - 0.1, s + 0.1, o0, o1, cfg.lintel_m, h, "door", MAT_PANELS, (0.6, 0.5, 0.4))
            )
            n_doors += 1
        # Pillars on alternate sides, clear of doorways.
        n = int(length // cfg.pillar_every_m)
        for i in range(n):
            s = a0 + cfg.pillar_every_m * (i + 0.5)
            if min(abs(s - (a0 + length * (j + 0.5) / k)) for j in range(k)) < 1.5:
                continue
            if i % 2 == 0:
                boxes.append(
                    _along(
                        axis,
                        s - p / 2,
                        s + p / 2,
                        w0,
                        w0 + p,
                        0.0,
                        h,
                        "pillar",
                        MAT_CONCRETE,
                        (0.7, 0.7, 0.72),
                    )
                )
            else:
                boxes.append(
                    _along(
                        axis,
                        s - p / 2,
                        s + p / 2,
                        w1 - p,
                        w1,
                        0.0,
                        h,
                        "pillar",
                        MAT_CONCRETE,
                        (0.7, 0.7, 0.72),
                    )
                )
            n_pillars += 1
    notes = {
        "corridor_width_m": c,
        "corridor_width_at_pillar_m": c - p,
        "door_opening_m": cfg.door_opening_m,
        "loop_length_m": 2 * (lx - c) + 2 * (wy - c),
        "doorways": n_doors,
        "pillars": n_pillars,
    }
    return ArenaSpec(
        "hallway",
        (0.0, lx, 0.0, wy),
        h,
        boxes,
        notes,
        (HEIGHT_MIN_CM / 100.0, min(HEIGHT_MAX_CM / 100.0, cfg.lintel_m - 0.2)),
    )


def _along(
    axis: str,
    a0: float,
    a1: float,
    w0: float,
    w1: float,
    z0: float,
    z1: float,
    kind: str,
    mat: int,
    col: tuple[float, float, float],
) -> Box:
    """A box given by its extent along a corridor (axis) and across it."""
    if axis == "x":
        return box_from_bounds((a0, w0, z0), (a1, w1, z1), kind, mat, col)
    return box_from_bounds((w0, a0, z0), (w1, a1, z1), kind, mat, col)


# ---------------------------------------------------------------- testbed


@dataclass(frozen=True)
class TestbedConfig:
    """The paper's real test hall: 30 x 30 x 8 m with boxes, columns and hanging panels."""

    size_m: float = 30.0
    height_m: float = 8.0
    #: Obstacle counts per density.
    counts: tuple[tuple[str, int], ...] = (("low", 14), ("medium", 30), ("high", 55))
    #: Minimum free gap between obstacle footprints (m): keeps every part of the hall reachable.
    min_gap_m: float = 1.4


def build_testbed(cfg: TestbedConfig = TestbedConfig(), density: str = "medium", seed: int = 0) -> ArenaSpec:
    counts = dict(cfg.counts)
    if density not in counts:
        raise ValueError(f"unknown density {density!r}; expected one of {tuple(counts)}")
    rng = np.random.default_rng(seed + 7919 * DENSITIES.index(density))
    s, h = cfg.size_m, cfg.height_m
    boxes = _shell(0.0, s, 0.0, s, h, MAT_CONCRETE, (0.8, 0.8, 0.78))
    placed: list[tuple[float, float, float, float]] = []
    kinds = ("box", "column", "panel")
    tries = 0
    while len(placed) < counts[density] and tries < 5000:
        tries += 1
        kind = kinds[int(rng.choice(3, p=[0.45, 0.3, 0.25]))]
        if kind == "box":
            hx, hy = rng.uniform(0.3, 1.2, 2)
            z0, z1 = 0.0, float(rng.uniform(0.6, 2.6))
            mat = int(rng.choice([MAT_PLANKS, MAT_NOISE, MAT_CHECKER]))
        elif kind == "column":
            hx = hy = float(rng.uniform(0.2, 0.45))
            z0, z1 = 0.0, h
            mat = MAT_CONCRETE
        else:
            # Thin hanging panels: the tunnelling test case, and something to fly under.
            if rng.random() < 0.5:
                hx, hy = float(rng.uniform(0.6, 1.6)), 0.025
            else:
                hx, hy = 0.025, float(rng.uniform(0.6, 1.6))
            z0, z1 = float(rng.uniform(1.2, 2.0)), h
            mat = int(rng.choice([MAT_STRIPES, MAT_PANELS]))
        x = float(rng.uniform(1.5 + hx, s - 1.5 - hx))
        y = float(rng.uniform(1.5 + hy, s - 1.5 - hy))
        fp = (x - hx, x + hx, y - hy, y + hy)
        g = cfg.min_gap_m
        if any(
            fp[0] < q[1] + g and q[0] < fp[1] + g and fp[2] < q[3] + g and q[2] < fp[3] + g for q in placed
        ):
            continue
        placed.append(fp)
        boxes.append(box_from_bounds((fp[0], fp[2], z0), (fp[1], fp[3], z1), kind, mat, _colour(rng)))
    notes = {"obstacles_requested": counts[density], "min_gap_m": cfg.min_gap_m}
    return ArenaSpec(f"testbed-{density}", (0.0, s, 0.0, s), h, boxes, notes)


# ---------------------------------------------------------------- warehouse


@dataclass(frozen=True)
class WarehouseConfig:
    length_m: float = 40.0
    width_m: float = 30.0
    height_m: float = 6.0
    shelf_depth_m: float = 1.0
    shelf_height_m: float = 4.0
    aisle_m: float = 2.8
    cross_aisle_m: float = 3.2
    #: Shelf run length between cross aisles.
    run_m: float = 10.0
    #: Pallets standing in aisles (each a partial blockage), per aisle on average.
    pallets_per_aisle: float = 0.6


def build_warehouse(cfg: WarehouseConfig = WarehouseConfig(), seed: int = 0) -> ArenaSpec:
    rng = np.random.default_rng(seed)
    lx, wy, h = cfg.length_m, cfg.width_m, cfg.height_m
    boxes = _shell(0.0, lx, 0.0, wy, h, MAT_STRIPES, (0.75, 0.78, 0.85))
    margin = cfg.cross_aisle_m
    # Double-sided shelf rows along x (two shelves back to back), aisles between rows.
    row_w = 2 * cfg.shelf_depth_m
    y = margin
    rows = 0
    aisle_centres = []
    while y + row_w + margin <= wy:
        x = margin
        while x + 2.0 <= lx - margin:
            x1 = min(x + cfg.run_m, lx - margin)
            col = _colour(rng, 0.4, 0.9)
            boxes.append(
                box_from_bounds((x, y, 0.0), (x1, y + row_w, cfg.shelf_height_m), "shelf", MAT_STRIPES, col)
            )
            x = x1 + cfg.cross_aisle_m
        aisle_centres.append(y + row_w + cfg.aisle_m / 2)
        y += row_w + cfg.aisle_m
        rows += 1
    n_pallets = 0
    for yc in aisle_centres[:-1]:
        k = int(rng.poisson(cfg.pallets_per_aisle))
        for _ in range(k):
            px = float(rng.uniform(margin + 1, lx - margin - 1))
            side = 1 if rng.random() < 0.5 else -1
            py = yc + side * (cfg.aisle_m / 2 - 0.5)
            boxes.append(
                box_from_bounds(
                    (px - 0.6, py - 0.4, 0.0),
                    (px + 0.6, py + 0.4, float(rng.uniform(0.8, 1.6))),
                    "pallet",
                    MAT_PLANKS,
                    (0.7, 0.55, 0.35),
                )
            )
            n_pallets += 1
    # Columns of the building in the cross aisles.
    for cx in np.arange(
        margin + cfg.run_m + cfg.cross_aisle_m / 2, lx - margin, cfg.run_m + cfg.cross_aisle_m
    ):
        for cy in (margin / 2, wy - margin / 2):
            boxes.append(
                box_from_bounds(
                    (cx - 0.2, cy - 0.2, 0.0),
                    (cx + 0.2, cy + 0.2, h),
                    "column",
                    MAT_CONCRETE,
                    (0.7, 0.7, 0.7),
                )
            )
    notes = {
        "aisle_m": cfg.aisle_m,
        "cross_aisle_m": cfg.cross_aisle_m,
        "shelf_rows": rows,
        "pallets": n_pallets,
    }
    return ArenaSpec("warehouse", (0.0, lx, 0.0, wy), h, boxes, notes)


# ---------------------------------------------------------------- meta (procedural, training)


@dataclass(frozen=True)
class MetaConfig:
    """What the procedural generator draws from (the training distribution).

    Every length is a multiple of ``QUANTUM_M`` and heights and clutter sizes come from short
    lists, so the renderer needs only a few hundred distinct meshes for all layouts (pybullet
    never frees a mesh: see sim.world.World).
    """

    rooms_x: tuple[int, int] = (2, 4)
    rooms_y: tuple[int, int] = (2, 3)
    room_m: tuple[float, float] = (5.0, 9.0)
    heights_m: tuple[float, ...] = (3.0, 3.5, 4.0, 4.5)
    door_m: tuple[float, float] = (1.75, 3.25)
    #: Chance an interior wall segment is left out entirely (open plan).
    open_p: float = 0.25
    clutter_per_room: tuple[int, int] = (0, 5)
    #: Clutter: box half sizes, box heights, pillar half sizes, panel half lengths and bottoms (m).
    box_half_m: tuple[float, ...] = (0.25, 0.5, 0.75)
    box_height_m: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5)
    pillar_half_m: tuple[float, ...] = (0.15, 0.25, 0.35)
    panel_half_m: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25)
    panel_bottom_m: tuple[float, ...] = (1.5, 2.0)
    #: Chance that a row or column of the room grid is a corridor (``corridor_m`` wide) instead of
    #: a room. Corridors that meet at the outer walls make L-corners like the hallway's: rooms
    #: alone never show the policy a 2.5-3.5 m corridor that ends in a wall with the way on hidden
    #: beside the field of view. 0 (the default) draws no extra numbers, so layouts stay as before.
    corridor_p: float = 0.0
    corridor_m: tuple[float, float] = (2.5, 3.5)
    #: A wall along a corridor is always there, with one narrow door; one across a corridor is
    #: left out with ``corridor_open_p``, else it is a doorway partition as in the hallway.
    side_door_m: tuple[float, float] = (1.0, 1.5)
    corridor_open_p: float = 0.6
    #: Chance that a layout is a loop: corridors (``corridor_m`` wide) round one or two solid
    #: blocks (``loop_block_m`` a side), as the hallway's corridors run round its two: the pilot
    #: turns the same way corner after corner, which rooms and corridors that end never ask of it.
    #: Walls across the corridors are doorway partitions or open, as in corridor layouts. 0 (the
    #: default) draws no extra numbers, so layouts stay as before.
    loop_p: float = 0.0
    loop_block_m: tuple[float, float] = (6.0, 14.0)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MetaConfig:
        """Overrides from a config file (lists become tuples); unknown keys are refused."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown meta arena keys {unknown}; known keys: {sorted(names)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        cfg = cls(**values)
        for name in ("corridor_p", "loop_p"):
            if not 0.0 <= getattr(cfg, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(cfg, name)}")
        return cfg


QUANTUM_M = 0.25


def _q(v: float) -> float:
    return round(v / QUANTUM_M) * QUANTUM_M


#: Widths (m) a loop layout's solid blocks are laid in: a short list, so their meshes are few.
STRIPS_M = (2.0, 1.0, 0.5, 0.25)


def split_lengths(length: float, pieces: tuple[float, ...]) -> list[float] | None:
    """``length`` as a sum of ``pieces`` (descending; largest first), or None if it is not a
    multiple of the smallest (the tiled renderer's catalogue, and a loop block's strips)."""
    q = pieces[-1]
    n = round(length / q)
    if n <= 0 or abs(n * q - length) > 1e-6:
        return None
    out = []
    rest = length
    for piece in pieces:
        while rest >= piece - 1e-9:
            out.append(piece)
            rest -= piece
    return out


def build_meta(cfg: MetaConfig = MetaConfig(), seed: int = 0) -> ArenaSpec:
    rng = np.random.default_rng(seed)

    def pick(options: tuple[float, ...]) -> float:
        return float(options[int(rng.integers(len(options)))])

    loop = cfg.loop_p > 0 and bool(rng.random() < cfg.loop_p)
    if loop:
        # A ring of corridor cells round the interior cells, which are solid: columns and rows
        # alternate corridor, block, corridor (five columns: two blocks, a cross corridor between).
        nx, ny = int(rng.choice([3, 5])), 3
        narrow_x, narrow_y = np.arange(nx) % 2 == 0, np.arange(ny) % 2 == 0
        sizes_x = np.where(narrow_x, rng.uniform(*cfg.corridor_m, nx), rng.uniform(*cfg.loop_block_m, nx))
        sizes_y = np.where(narrow_y, rng.uniform(*cfg.corridor_m, ny), rng.uniform(*cfg.loop_block_m, ny))
    else:
        nx = int(rng.integers(cfg.rooms_x[0], cfg.rooms_x[1] + 1))
        ny = int(rng.integers(cfg.rooms_y[0], cfg.rooms_y[1] + 1))
        sizes_x = rng.uniform(*cfg.room_m, nx)
        sizes_y = rng.uniform(*cfg.room_m, ny)
        narrow_x = np.zeros(nx, bool)
        narrow_y = np.zeros(ny, bool)
    if cfg.corridor_p > 0 and not loop:
        for sizes, narrow in ((sizes_x, narrow_x), (sizes_y, narrow_y)):
            narrow[:] = rng.random(len(sizes)) < cfg.corridor_p
            sizes[narrow] = rng.uniform(*cfg.corridor_m, int(narrow.sum()))
    xs = np.concatenate([[0.0], np.cumsum([_q(v) for v in sizes_x])])
    ys = np.concatenate([[0.0], np.cumsum([_q(v) for v in sizes_y])])
    h = pick(cfg.heights_m)
    lx, wy = float(xs[-1]), float(ys[-1])
    wall_mat = int(rng.integers(0, 8))
    wall_col = _colour(rng, 0.5, 0.95)
    t = WALL_T
    o = QUANTUM_M  # outer walls overhang the corners by one quantum, so their lengths stay on the grid
    boxes = [
        box_from_bounds((-t, -t, -t), (lx + t, wy + t, 0.0), "floor", MAT_TILES, (0.75, 0.72, 0.65)),
        box_from_bounds((-t, -t, h), (lx + t, wy + t, h + t), "ceiling", MAT_PANELS, (0.9, 0.9, 0.92)),
        box_from_bounds((-o, -t, 0.0), (lx + o, 0.0, h), "outer", wall_mat, wall_col),
        box_from_bounds((-o, wy, 0.0), (lx + o, wy + t, h), "outer", wall_mat, wall_col),
        box_from_bounds((-t, -o, 0.0), (0.0, wy + o, h), "outer", wall_mat, wall_col),
        box_from_bounds((lx, -o, 0.0), (lx + t, wy + o, h), "outer", wall_mat, wall_col),
    ]
    half_t = WALL_T / 2
    doors: list[tuple[float, float]] = []

    def wall(x0: float, x1: float, y0: float, y1: float, along_x: bool, where: str = "room") -> None:
        """An interior wall segment with one doorway (or none at all: open plan).

        ``where``: ``room`` (between rooms), ``side`` (along a corridor) or ``across`` (a corridor).
        """
        if where == "side":
            door_m = cfg.side_door_m
        else:
            if rng.random() < (cfg.corridor_open_p if where == "across" else cfg.open_p):
                return
            door_m = cfg.door_m
        mat = int(rng.integers(0, 8))
        col = _colour(rng, 0.4, 0.95)
        a0, a1 = (x0, x1) if along_x else (y0, y1)
        dw = min(_q(float(rng.uniform(*door_m))), (a1 - a0) - 2 * QUANTUM_M)
        d0 = _q(float(rng.uniform(a0 + QUANTUM_M, a1 - QUANTUM_M - dw)))
        for s0, s1 in ((a0, d0), (d0 + dw, a1)):
            if s1 - s0 < QUANTUM_M - 1e-6:
                continue
            if along_x:
                boxes.append(box_from_bounds((s0, y0 - half_t, 0.0), (s1, y0 + half_t, h), "wall", mat, col))
            else:
                boxes.append(box_from_bounds((x0 - half_t, s0, 0.0), (x0 + half_t, s1, h), "wall", mat, col))
        mid = d0 + dw / 2
        doors.append((mid, y0) if along_x else (x0, mid))

    def where(span_narrow: bool, side_narrow: bool) -> str:
        return "across" if span_narrow else "side" if side_narrow else "room"

    def block(i: int, j: int) -> bool:
        """A loop layout's solid interior cell (its faces are the corridors' walls)."""
        return loop and not (narrow_x[i] or narrow_y[j])

    for i in range(1, nx):
        for j in range(ny):
            if block(i - 1, j) or block(i, j):
                continue
            w = where(bool(narrow_y[j]), bool(narrow_x[i - 1] or narrow_x[i]))
            wall(float(xs[i]), float(xs[i]), float(ys[j]), float(ys[j + 1]), along_x=False, where=w)
    for j in range(1, ny):
        for i in range(nx):
            if block(i, j - 1) or block(i, j):
                continue
            w = where(bool(narrow_x[i]), bool(narrow_y[j - 1] or narrow_y[j]))
            wall(float(xs[i]), float(xs[i + 1]), float(ys[j]), float(ys[j]), along_x=True, where=w)
    blocks = 0
    for i in range(nx):
        for j in range(ny):
            if block(i, j):
                # Solid, in strips of catalogue widths (the renderer's meshes stay few: World.build).
                blocks += 1
                mat, col = int(rng.integers(0, 8)), _colour(rng, 0.4, 0.95)
                y_s = float(ys[j])
                strips = split_lengths(float(ys[j + 1] - ys[j]), STRIPS_M)
                assert strips is not None  # cell sizes are on the QUANTUM_M grid
                for width in strips:
                    boxes.append(
                        box_from_bounds(
                            (float(xs[i]), y_s, 0.0), (float(xs[i + 1]), y_s + width, h), "wall", mat, col
                        )
                    )
                    y_s += width
    # Clutter in each room, kept off doorways so every room stays reachable.
    for i in range(nx):
        for j in range(ny):
            if block(i, j):
                continue
            k = int(rng.integers(cfg.clutter_per_room[0], cfg.clutter_per_room[1] + 1))
            placed: list[tuple[float, float, float, float]] = []
            for _ in range(k * 4):
                if len(placed) >= k:
                    break
                kind = ("box", "pillar", "panel")[int(rng.choice(3, p=[0.5, 0.3, 0.2]))]
                if kind == "box":
                    hx, hy = pick(cfg.box_half_m), pick(cfg.box_half_m)
                    z0, z1 = 0.0, min(pick(cfg.box_height_m), h - 0.5)
                elif kind == "pillar":
                    hx = hy = pick(cfg.pillar_half_m)
                    z0, z1 = 0.0, h
                else:
                    length = pick(cfg.panel_half_m)
                    hx, hy = (length, 0.025) if rng.random() < 0.5 else (0.025, length)
                    z0, z1 = min(pick(cfg.panel_bottom_m), h - 0.5), h
                x = (
                    float(rng.uniform(xs[i] + 1.2 + hx, xs[i + 1] - 1.2 - hx))
                    if xs[i + 1] - xs[i] > 2.4 + 2 * hx
                    else None
                )
                y = (
                    float(rng.uniform(ys[j] + 1.2 + hy, ys[j + 1] - 1.2 - hy))
                    if ys[j + 1] - ys[j] > 2.4 + 2 * hy
                    else None
                )
                if x is None or y is None:
                    continue
                fp = (float(x - hx), float(x + hx), float(y - hy), float(y + hy))
                if any(math.hypot(x - dx, y - dy) < 1.8 + max(hx, hy) for dx, dy in doors):
                    continue
                if any(
                    fp[0] < q[1] + 1.2 and q[0] < fp[1] + 1.2 and fp[2] < q[3] + 1.2 and q[2] < fp[3] + 1.2
                    for q in placed
                ):
                    continue
                placed.append(fp)
                mat = int(rng.integers(0, 8))
                boxes.append(Box((x, y, (z0 + z1) / 2), (hx, hy, (z1 - z0) / 2), kind, mat, _colour(rng)))
    notes = {"rooms": nx * ny - blocks, "height_m": h, "doorways": len(doors)}
    widths = np.concatenate([np.diff(xs)[narrow_x], np.diff(ys)[narrow_y]])
    if cfg.corridor_p > 0 or loop:
        notes["corridors"] = len(widths)
    if cfg.loop_p > 0:
        notes["loop_blocks"] = blocks
    if len(widths):
        notes["corridor_min_m"], notes["corridor_max_m"] = float(widths.min()), float(widths.max())
    return ArenaSpec("meta", (0.0, lx, 0.0, wy), h, boxes, notes, (0.3, min(2.8, h - 0.3)), tiled=True)


# ---------------------------------------------------------------- registry, maps, start poses


def build_arena(
    name: str, density: str = "medium", seed: int = 0, meta: MetaConfig | None = None
) -> ArenaSpec:
    """The arena ``name`` (one of :data:`ARENAS`); ``density`` applies to the testbed only,
    ``meta`` (the generator's settings) to ``meta`` only."""
    if name == "hallway":
        return build_hallway(seed=seed)
    if name == "testbed":
        return build_testbed(density=density, seed=seed)
    if name == "warehouse":
        return build_warehouse(seed=seed)
    if name == "meta":
        return build_meta(meta or MetaConfig(), seed=seed)
    raise ValueError(f"unknown arena {name!r}; expected one of {ARENAS}")


@dataclass(frozen=True)
class ArenaMap:
    """A top-down occupancy image for plots.

    ``occupancy[i, j]`` is True where anything overlaps the flight band in the cell whose centre
    is ``(xmin + (j + 0.5) * cell_m, ymin + (i + 0.5) * cell_m)``: row 0 is the south edge, so
    plot with ``imshow(occupancy, origin="lower", extent=extent)``.
    """

    occupancy: np.ndarray
    extent: tuple[float, float, float, float]
    cell_m: float

    def image(self) -> np.ndarray:
        """uint8 image, 255 = occupied, row 0 = south (same orientation as ``occupancy``)."""
        return self.occupancy.astype(np.uint8) * 255

    def to_dict(self) -> dict[str, Any]:
        return {"image": self.image(), "extent": self.extent, "cell_m": self.cell_m}


def arena_map(
    spec: ArenaSpec, cell_m: float = 0.1, inflate_m: float = 0.0, band_m: tuple[float, float] | None = None
) -> ArenaMap:
    """Occupancy of the flight band (boxes grown by ``inflate_m`` horizontally)."""
    x0, x1, y0, y1 = spec.extent
    nx = math.ceil((x1 - x0) / cell_m)
    ny = math.ceil((y1 - y0) / cell_m)
    occ = np.zeros((ny, nx), dtype=bool)
    z0, z1 = band_m or spec.band_m
    for b in spec.boxes:
        lo, hi = b.lo, b.hi
        if hi[2] <= z0 or lo[2] >= z1 or b.kind in ("floor", "ceiling"):
            continue
        j0 = max(0, math.floor((lo[0] - inflate_m - x0) / cell_m))
        j1 = min(nx, math.ceil((hi[0] + inflate_m - x0) / cell_m))
        i0 = max(0, math.floor((lo[1] - inflate_m - y0) / cell_m))
        i1 = min(ny, math.ceil((hi[1] + inflate_m - y0) / cell_m))
        occ[i0:i1, j0:j1] = True
    if inflate_m > 0:
        k = math.ceil(inflate_m / cell_m)
        occ[:k, :] = occ[-k:, :] = True
        occ[:, :k] = occ[:, -k:] = True
    return ArenaMap(occ, spec.extent, cell_m)


def outline_boxes(spec: ArenaSpec, band_m: tuple[float, float] | None = None) -> list[list[float]]:
    """The obstacles reaching into the flight band as top-down rectangles ``[x0, y0, x1, y1]``."""
    z0, z1 = band_m or spec.band_m
    return [
        [round(float(v), 3) for v in (b.lo[0], b.lo[1], b.hi[0], b.hi[1])]
        for b in spec.boxes
        if not (b.hi[2] <= z0 or b.lo[2] >= z1 or b.kind in ("floor", "ceiling"))
    ]


@dataclass(frozen=True)
class Pose:
    """Vehicle pose: position (m, world) and yaw (deg, clockwise seen from above, 0 = +x)."""

    x: float
    y: float
    z: float
    yaw_deg: float


def _free_run(occ: np.ndarray, i: int, j: int, di: float, dj: float, limit: int) -> int:
    ny, nx = occ.shape
    for k in range(1, limit):
        ii, jj = round(i + di * k), round(j + dj * k)
        if not (0 <= ii < ny and 0 <= jj < nx) or occ[ii, jj]:
            return k
    return limit


class StartSampler:
    """Free start poses: clear of everything by ``clearance_m``, facing a free direction."""

    def __init__(
        self, spec: ArenaSpec, clearance_m: float = 0.7, height_m: float = 1.0, cell_m: float = 0.1
    ) -> None:
        self.spec = spec
        self.height_m = height_m
        self.map = arena_map(spec, cell_m, inflate_m=clearance_m)
        self._free = np.argwhere(~self.map.occupancy)
        if len(self._free) == 0:
            raise ValueError(f"arena {spec.name} has no free start cell with {clearance_m} m clearance")
        self._dirs = [
            (math.sin(math.radians(-a)), math.cos(math.radians(-a)), float(a)) for a in range(0, 360, 15)
        ]

    def sample(self, rng: np.random.Generator) -> Pose:
        i, j = (int(v) for v in self._free[int(rng.integers(len(self._free)))])
        cell = self.map.cell_m
        limit = int(6.0 / cell)
        # Yaw: among directions with a free run of at least 1.5 m, one at random (else the best).
        runs = [(_free_run(self.map.occupancy, i, j, di, dj, limit), yaw) for di, dj, yaw in self._dirs]
        good = [yaw for run, yaw in runs if run * cell >= 1.5]
        yaw = good[int(rng.integers(len(good)))] if good else max(runs)[1]
        x0, _, y0, _ = self.map.extent
        return Pose(x0 + (j + 0.5) * cell, y0 + (i + 0.5) * cell, self.height_m, float(yaw))

    def fixed(self, index: int, seed: int = 0) -> Pose:
        """The ``index``-th fixed start pose of this arena (same for every run with this seed)."""
        return self.sample(np.random.default_rng([seed, int(index), 0x5EED]))


def arena_stats(spec: ArenaSpec) -> dict[str, float]:
    """Numbers for the docs: floor and free area at flight height, obstacle count, notes."""
    m = arena_map(spec, 0.1)
    x0, x1, y0, y1 = spec.extent
    free = float((~m.occupancy).sum()) * m.cell_m**2
    return {
        "floor_m2": round((x1 - x0) * (y1 - y0), 1),
        "free_m2": round(free, 1),
        "height_m": round(spec.height_m, 2),
        "obstacles": len(spec.obstacles),
        "boxes": len(spec.boxes),
        **{k: round(float(v), 2) for k, v in spec.notes.items()},
    }
