"""Procedural textures (numpy, no downloads) so RGB frames carry monocular depth cues.

A depth network learns from texture gradients, perspective of regular patterns and shading; flat
colours give it nothing. Each texture is a small grey-level pattern (tinted per body by its
``rgbaColor``) written once as PNG into a cache folder, because ``pybullet.loadTexture`` takes a
file name. Textures tile (UVs run past 1), one tile per ``tile_m`` metres of surface.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

SIZE = 64
#: Names in a stable order: a material index in an arena spec is an index into this tuple.
NAMES = ("noise", "bricks", "planks", "tiles", "stripes", "concrete", "checker", "panels")
#: Metres of surface one texture tile covers (before any per-body scale).
TILE_M = 1.0


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Value noise in [0, 1] that tiles (wrap-around interpolation)."""
    grid = rng.random((cells, cells)).astype(np.float32)
    big = np.tile(grid, (3, 3))
    scale = size / cells
    out = cv2.resize(big, (int(3 * cells * scale), int(3 * cells * scale)), interpolation=cv2.INTER_CUBIC)
    return np.clip(out[size : 2 * size, size : 2 * size], 0.0, 1.0)


def _noise(rng: np.random.Generator) -> np.ndarray:
    return 0.35 + 0.45 * _smooth_noise(rng, SIZE, 8) + 0.2 * rng.random((SIZE, SIZE))


def _bricks(rng: np.random.Generator) -> np.ndarray:
    img = 0.55 + 0.25 * _smooth_noise(rng, SIZE, 16)
    rows = 8
    h = SIZE // rows
    for r in range(rows):
        img[r * h, :] = 0.2
        off = (h * 2) if r % 2 else 0
        for x in range(off, SIZE + off, h * 4):
            img[r * h : (r + 1) * h, x % SIZE] = 0.2
    return img


def _planks(rng: np.random.Generator) -> np.ndarray:
    y = np.linspace(0, 1, SIZE, dtype=np.float32)[:, None]
    grain = 0.5 + 0.3 * np.sin(2 * np.pi * (6 * y + 0.3 * _smooth_noise(rng, SIZE, 4)))
    img = grain * (0.8 + 0.2 * _smooth_noise(rng, SIZE, 8))
    img[:, :: SIZE // 4] = 0.15
    return img


def _tiles(rng: np.random.Generator) -> np.ndarray:
    img = 0.7 + 0.15 * _smooth_noise(rng, SIZE, 16)
    step = SIZE // 4
    img[::step, :] = 0.25
    img[:, ::step] = 0.25
    return img


def _stripes(rng: np.random.Generator) -> np.ndarray:
    x = np.arange(SIZE)[None, :]
    img = np.where((x // (SIZE // 8)) % 2 == 0, 0.85, 0.35).astype(np.float32)
    return np.broadcast_to(img, (SIZE, SIZE)) * (0.85 + 0.15 * _smooth_noise(rng, SIZE, 8))


def _concrete(rng: np.random.Generator) -> np.ndarray:
    return 0.45 + 0.3 * _smooth_noise(rng, SIZE, 4) + 0.25 * _smooth_noise(rng, SIZE, 32)


def _checker(rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    img = np.where(((x // 16) + (y // 16)) % 2 == 0, 0.9, 0.3).astype(np.float32)
    return img * (0.9 + 0.1 * rng.random((SIZE, SIZE)))


def _panels(rng: np.random.Generator) -> np.ndarray:
    img = 0.6 + 0.2 * _smooth_noise(rng, SIZE, 8)
    img[:, :2] = 0.2
    img[:2, :] = 0.2
    img[SIZE // 2 - 3 : SIZE // 2 + 3, SIZE // 4 : 3 * SIZE // 4] = 0.95
    return img


_MAKERS: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    "noise": _noise,
    "bricks": _bricks,
    "planks": _planks,
    "tiles": _tiles,
    "stripes": _stripes,
    "concrete": _concrete,
    "checker": _checker,
    "panels": _panels,
}


def make_texture(name: str, seed: int = 0) -> np.ndarray:
    """A SIZE x SIZE x 3 uint8 grey-level texture (the body's colour tints it)."""
    rng = np.random.default_rng(seed)
    g = np.clip(_MAKERS[name](rng), 0.0, 1.0)
    return np.repeat((g * 255).astype(np.uint8)[:, :, None], 3, axis=2)


def cache_dir() -> Path:
    """Per-user cache of the PNGs (regenerated when this module's makers change)."""
    h = hashlib.sha1(Path(__file__).read_bytes()).hexdigest()[:10]
    d = Path(os.environ.get("MAVNAV_CACHE", tempfile.gettempdir())) / f"mavnav-textures-{h}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def texture_files(seed: int = 0) -> list[Path]:
    """PNG paths in :data:`NAMES` order, written on first use (atomic rename: parallel envs)."""
    d = cache_dir()
    out = []
    for i, name in enumerate(NAMES):
        path = d / f"{name}-{seed}.png"
        if not path.exists():
            tmp = d / f".{name}-{seed}-{os.getpid()}.png"
            cv2.imwrite(str(tmp), make_texture(name, seed + 1000 * i))
            tmp.replace(path)
        out.append(path)
    return out
