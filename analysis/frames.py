"""The command line shared by the frame-by-frame view analyses (``view_versions``, ``metric_views``).

Each flies the shipped policy through held-out arenas and compares views of the same frames; they
take the same arguments and open their table the same way.
"""

from __future__ import annotations

import argparse
import os

ARENAS = ("hallway", "testbed:medium", "testbed:high", "warehouse")


def frames_parser(doc: str | None, steps: int) -> argparse.ArgumentParser:
    """``--policy``, ``--arena`` (repeatable), ``--steps`` (frames per arena) and ``--seed``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="models/policy/dppo.pt", help="(default: models/policy/dppo.pt)")
    ap.add_argument("--arena", action="append", help=f"(repeatable; default: {', '.join(ARENAS)})")
    ap.add_argument("--steps", type=int, default=steps, help=f"frames per arena (default: {steps})")
    ap.add_argument("--seed", type=int, default=0, help="(default: 0)")
    return ap


def start_table(name: str, policy: str, columns: list[str]) -> None:
    """One thread for torch (the figures are per frame, not timings), then the table's head."""
    import torch

    torch.set_num_threads(1)
    print(f"# analysis.{name}  policy {policy}  load {os.getloadavg()[0]:.2f}")
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
