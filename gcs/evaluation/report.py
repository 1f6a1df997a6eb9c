"""Evaluation outputs: ``msf.json``, ``msf.md`` (the table), path maps, and the training return curve.

Path maps: one figure per (arena, policy) with one panel per run, the arena's occupancy in grey,
the start as a green star, the path as a blue line and the collision as a red star. The return
curve: raw episodic return against episode number with its moving average, from a training
run's ``episodes.csv`` (or its TensorBoard ``charts/episodic_return`` when there is no CSV).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs.evaluation.runner import RunRecord
from shared.msf import FlightAccount, summarise

log = logging.getLogger(__name__)


def _matplotlib() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def summary_rows(records: Sequence[RunRecord]) -> list[dict[str, Any]]:
    """One row per (arena, density, policy, depth, mode): MSF mean/max/min/std and net progress."""
    groups: dict[tuple[str, str, str, str, str], list[RunRecord]] = defaultdict(list)
    for r in records:
        groups[(r.arena, r.density, r.policy, r.depth, r.mode)].append(r)
    rows = []
    for (arena, density, policy, depth, mode), recs in groups.items():
        flights = []
        for r in recs:
            # Rebuild accounts so the summary uses shared.msf's one definition of the numbers.
            f = FlightAccount(cap_m=None)
            f.distance_m, f.max_reach_m, f.collided = r.safe_flight_m, r.max_reach_m, r.collided
            flights.append(f)
        s = summarise(flights).row()
        s["mean_area_m2"] = float(np.mean([r.area_m2 for r in recs]))
        # Standard error of the mean (sample std / sqrt(n)): one long run moves a mean of ten a lot.
        sf = np.array([r.safe_flight_m for r in recs])
        s["se_m"] = float(sf.std(ddof=1) / np.sqrt(len(sf))) if len(sf) > 1 else float("nan")
        rows.append(
            {
                "arena": arena,
                "density": density,
                "policy": policy,
                "depth": depth,
                "mode": mode,
                **s,
                "capped": sum(r.capped for r in recs),
                "mean_steps": float(np.mean([r.steps for r in recs])),
                # What the reflex did over these runs (``gcs eval --reflex``); absent without one.
                **({"reflex": _reflex_totals(recs)} if any(r.reflex for r in recs) else {}),
            }
        )
    return rows


def _reflex_totals(recs: Sequence[RunRecord]) -> dict[str, int]:
    totals: dict[str, int] = defaultdict(int)
    for r in recs:
        for k, v in r.reflex.items():
            totals[k] += v
    return dict(totals)


def markdown_table(rows: Sequence[dict[str, Any]], cap_m: float | None = None) -> str:
    head = (
        "| arena | policy | depth | mode | runs | MSF mean (m) | SE (m) | max (m) | std (m) | collisions | "
        "reach (m) | area (m²) |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        arena = r["arena"] if r["arena"] != "testbed" else f"testbed ({r['density']})"
        lines.append(
            f"| {arena} | {r['policy']} | {r['depth']} | {r['mode']} | {r['runs']} | {r['mean_m']:.1f} | "
            f"{r.get('se_m', float('nan')):.1f} | "
            f"{r['max_m']:.1f} | {r['std_m']:.1f} | {r['collisions']}/{r['runs']} | "
            f"{r['mean_reach_m']:.1f} | {r['mean_area_m2']:.0f} |"
        )
    note = f"\nCap: {cap_m:g} m per run. " if cap_m is not None else "\n"
    note += (
        "MSF = horizontal path length until the first collision (or the cap), mean over the runs; "
        "SE = its standard error (sample std / sqrt(runs)).\n"
    )
    for r in rows:
        if "reflex" in r:
            t = r["reflex"]
            n = max(sum(t.values()), 1)
            note += (
                f"Reflex on ({r['arena']}, {r['policy']}): of {sum(t.values())} decisions, "
                + ", ".join(
                    f"{k} {t.get(k, 0)} ({t.get(k, 0) / n:.1%})" for k in ("pass", "veto", "turn", "forced")
                )
                + " (a turn in place flies no distance).\n"
            )
    return head + "\n".join(lines) + "\n" + note


def _occupancy(m: Any) -> tuple[np.ndarray, tuple[float, float, float, float]] | None:
    if m is None:
        return None
    if isinstance(m, dict):
        occ = m.get("occupancy", m.get("image"))
        return np.asarray(occ), tuple(m["extent"])
    return np.asarray(m.occupancy), tuple(m.extent)


def plot_paths(records: Sequence[RunRecord], arena_map: Any, path: Path, title: str) -> Path:
    plt = _matplotlib()
    n = len(records)
    cols = min(5, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    occ = _occupancy(arena_map)
    for k, ax in enumerate(axes.flat):
        if k >= n:
            ax.axis("off")
            continue
        r = records[k]
        if occ is not None:
            ax.imshow(
                occ[0],
                origin="lower",
                extent=occ[1],
                cmap="Greys",
                vmin=0,
                vmax=2 * max(1, int(occ[0].max())),
            )
        xy = np.asarray(r.path, dtype=float).reshape(-1, 2)
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=0.8)
            ax.plot(xy[0, 0], xy[0, 1], "*", color="tab:green", ms=12, mec="k", mew=0.5)
        if r.collision_xy is not None:
            ax.plot(r.collision_xy[0], r.collision_xy[1], "*", color="tab:red", ms=12, mec="k", mew=0.5)
        ax.set_title(f"run {r.run}: {r.safe_flight_m:.1f} m", fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def read_returns(run: Path) -> np.ndarray:
    """Raw episodic returns in episode order from a run directory, its episodes.csv, or its tb/."""
    run = Path(run)
    csv_path = run if run.suffix == ".csv" else run / "episodes.csv"
    if csv_path.is_file():
        with open(csv_path, newline="") as f:
            rows = list(csv.DictReader(f))
        rows.sort(key=lambda r: int(r["episode"]))
        return np.array([float(r["return_raw"]) for r in rows], dtype=np.float64)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = run / "tb" if (run / "tb").is_dir() else run
    ea = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    ea.Reload()
    if "charts/episodic_return" not in ea.Tags().get("scalars", []):
        raise FileNotFoundError(f"no episodes.csv and no charts/episodic_return in {run}")
    return np.array([e.value for e in ea.Scalars("charts/episodic_return")], dtype=np.float64)


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if len(x) == 0:
        return x
    w = max(1, min(window, len(x)))
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x)
    # A trailing window that grows over the first episodes, so the curve starts at episode 1.
    for i in range(len(x)):
        lo = max(0, i + 1 - w)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def plot_return_curve(run: Path, path: Path, window: int = 100, label: str | None = None) -> Path:
    """Moving-average raw return against episodes (the paper's training figure)."""
    plt = _matplotlib()
    ret = read_returns(run)
    ep = np.arange(1, len(ret) + 1)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(ep, ret, color="tab:blue", alpha=0.25, lw=0.6, label="episode return")
    ax.plot(ep, moving_average(ret, window), color="tab:blue", lw=1.8, label=f"moving average ({window})")
    ax.set_xlabel("episode")
    ax.set_ylabel("return (raw)")
    ax.set_title(label or f"training return: {Path(run).name}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_outputs(
    records: Sequence[RunRecord], maps: dict[str, Any], out: Path, meta: dict[str, Any], plots: bool = True
) -> dict[str, Path]:
    """Write msf.json, msf.md and the path maps into ``out``; returns what was written."""
    out.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(records)
    written: dict[str, Path] = {}
    (out / "msf.json").write_text(
        json.dumps({"meta": meta, "summary": rows, "runs": [r.to_dict() for r in records]}, indent=1)
    )
    written["json"] = out / "msf.json"
    (out / "msf.md").write_text(markdown_table(rows, meta.get("cap_m")))
    written["table"] = out / "msf.md"
    if plots:
        groups: dict[tuple[str, str, str], list[RunRecord]] = defaultdict(list)
        for r in records:
            groups[(r.arena, r.density, r.policy)].append(r)
        for (arena, density, policy), recs in groups.items():
            name = f"paths_{arena}-{density}_{policy}.png"
            title = f"{arena} ({density}), {policy}, depth={recs[0].depth}, mode={recs[0].mode}"
            written[name] = plot_paths(recs, maps.get(f"{arena}:{density}"), out / name, title)
    return written


class RunProgress:
    """One progress line per finished run, with the time so far and an estimate of the rest.

    Runs differ a lot in length (a collision at 5 m, a flight to the cap), so the estimate is the
    mean time per finished run times the runs left: rough, and said as such ("about").
    """

    def __init__(self, total: int) -> None:
        import time

        self.total = total
        self.done = 0
        self._clock = time.monotonic
        self.t0 = self._clock()

    def line(self, rec: RunRecord, note: str = "") -> str:
        self.done += 1
        elapsed = self._clock() - self.t0
        left = elapsed / self.done * (self.total - self.done)
        return (
            f"run {self.done}/{self.total} {rec.arena}:{rec.density} {rec.policy} #{rec.run}: "
            f"{rec.safe_flight_m:.1f} m{note}; {elapsed / 60:.1f} min elapsed, "
            f"about {left / 60:.1f} min to go"
        )
