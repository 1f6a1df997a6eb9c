"""The command line shared by the frame-by-frame view analyses (``view_versions``, ``metric_views``).

Each flies the shipped policy through held-out arenas and compares views of the same frames; they
take the same arguments and open their table the same way.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable

import numpy as np

ARENAS = ("hallway", "testbed:medium", "testbed:high", "warehouse")


def frames_parser(doc: str | None, steps: int) -> argparse.ArgumentParser:
    """``--policy``, ``--arena`` (repeatable), ``--steps`` (frames per arena) and ``--seed``."""
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--policy", default="models/policy/dppo.pt", help="(default: models/policy/dppo.pt)")
    ap.add_argument("--arena", action="append", help=f"(repeatable; default: {', '.join(ARENAS)})")
    ap.add_argument("--steps", type=int, default=steps, help=f"frames per arena (default: {steps})")
    ap.add_argument("--seed", type=int, default=0, help="(default: 0)")
    return ap


class Walk:
    """The policy's own flight with 30 % random moves (so near-wall frames are in the sample).

    ``env`` is a held-out arena (``"testbed:high"``: arena and density); each episode after the
    first starts at the next start pose.
    """

    def __init__(self, arena: str, seed: int, max_steps: int = 400) -> None:
        import gymnasium as gym

        name, _, density = arena.partition(":")
        self.env = gym.make(
            "sim:MavNav-v0", arena=name, density=density or "medium", seed=seed, max_steps=max_steps
        )
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.episode = 0
        self.env.reset(seed=seed, options={"start_index": 0})

    def step(self, move: int) -> None:
        """Fly ``move`` (or, 30 % of the time, a random one); a new episode after a collision."""
        action = int(self.rng.integers(0, 49)) if self.rng.random() < 0.3 else move
        _, _, terminated, truncated, _ = self.env.step(action)
        if terminated or truncated:
            self.episode += 1
            self.env.reset(seed=self.seed + self.episode, options={"start_index": self.episode})

    def close(self) -> None:
        self.env.close()


def pct(x: float, digits: int = 0) -> str:
    """A share as a percentage; "-" where it is undefined (nothing to count it over)."""
    return "-" if math.isnan(x) else f"{100 * x:.{digits}f} %"


def print_table(
    name: str,
    args: argparse.Namespace,
    columns: list[str],
    compare: Callable[[str, str, int, int], dict[str, float]],
    cells: Callable[[dict[str, float]], list[str]],
) -> None:
    """One row per arena: ``compare(policy, arena, steps, seed)``, its arena, frames and ``cells``.

    Torch gets one thread (the figures are per frame, not timings); rows print as they come.
    """
    import torch

    torch.set_num_threads(1)
    print(f"# analysis.{name}  policy {args.policy}  load {os.getloadavg()[0]:.2f}")
    print("| " + " | ".join(["arena", "frames", *columns]) + " |")
    print("|" + "---|" * (len(columns) + 2))
    for arena in args.arena or ARENAS:
        r = compare(args.policy, arena, args.steps, args.seed)
        print("| " + " | ".join([arena, f"{r['frames']:.0f}", *cells(r)]) + " |", flush=True)
