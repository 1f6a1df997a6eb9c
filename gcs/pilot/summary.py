"""The flight summary (JSON) and the top-down path plot the pilot writes on exit."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shared.messages import ArenaOutline

log = logging.getLogger(__name__)

SUMMARY_NAME = "flight_summary.json"
PLOT_NAME = "flight_path.png"


def percentiles(values: Iterable[float], qs: Sequence[float] = (50, 99)) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ...}`` in the values' units (None when there are none)."""
    arr = np.asarray(list(values), dtype=np.float64)
    out: dict[str, float | None] = {}
    for q in qs:
        out[f"p{q:g}"] = None if arr.size == 0 else round(float(np.percentile(arr, q)), 3)
    return out


def write_summary(out_dir: Path, summary: dict[str, Any]) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / SUMMARY_NAME
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=False) + "\n")
    tmp.replace(path)
    return path


def plot_path(
    path_xyz: Sequence[tuple[float, float, float]],
    collisions_xy: Sequence[tuple[float, float]],
    out_png: Path,
    title: str = "",
    outline: ArenaOutline | None = None,
) -> Path | None:
    """Top-down plot (world x right, y up, metres): start green star, path blue, collisions red stars,
    and the arena's walls and obstacles in grey where the simulator published them (``sim/map``).

    Returns None (and writes nothing) when there is no pose to draw.
    """
    if len(path_xyz) == 0:
        return None
    import matplotlib

    matplotlib.use("Agg")  # headless: never needs a display
    import matplotlib.pyplot as plt

    xy = np.asarray([(p[0], p[1]) for p in path_xyz], dtype=np.float64)
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    try:
        if outline is not None:
            from matplotlib.patches import Rectangle

            for x0, y0, x1, y1 in outline.boxes:
                ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.55", lw=0, zorder=1))
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=1.6, label="path")
        ax.plot(xy[0, 0], xy[0, 1], "*", color="green", ms=16, label="start", zorder=5)
        if collisions_xy:
            c = np.asarray(collisions_xy, dtype=np.float64)
            ax.plot(c[:, 0], c[:, 1], "*", color="red", ms=16, label="collision", zorder=6)
        ax.set_aspect("equal", adjustable="datalim")
        span = float(np.ptp(xy, axis=0).max()) if len(xy) > 1 else 0.0
        if span < 1.0 or not math.isfinite(span):
            cx, cy = xy.mean(axis=0)
            ax.set_xlim(cx - 1, cx + 1)
            ax.set_ylim(cy - 1, cy + 1)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        if title:
            ax.set_title(title)
        out_png.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(out_png)
    finally:
        plt.close(fig)
    return out_png
