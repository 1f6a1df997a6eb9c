"""Where a result came from: the commit the code ran at, so a figure can be replayed to the decision."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def git_commit() -> dict[str, Any]:
    """The commit this code runs from, and whether the tree had local changes (read-only git).

    ``{"commit": None, "dirty": None}`` outside a git checkout (an installed wheel, no git).
    """
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=10,
                check=True,
            ).stdout.strip()
        )
        return {"commit": sha, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def short_commit() -> str:
    """:func:`git_commit` as a benchmark header prints it: the commit's first 7 hex digits,
    ``+dirty`` when the tree had local changes, ``?`` outside a git checkout."""
    c = git_commit()
    return "?" if c["commit"] is None else c["commit"][:7] + ("+dirty" if c["dirty"] else "")
