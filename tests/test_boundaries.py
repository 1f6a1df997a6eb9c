"""edge, gcs and sim share only ``shared``; the edge and shared stay light (no torch, no pybullet)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROGRAMS = ("edge", "gcs", "sim")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("pkg", [*PROGRAMS, "shared"])
def test_packages_import_only_shared(pkg: str) -> None:
    forbidden = set(PROGRAMS) - {pkg}
    if pkg == "shared":
        forbidden = set(PROGRAMS) | {"torch", "pybullet"}
    bad = {
        str(f.relative_to(REPO)): sorted(_imports(f) & forbidden)
        for f in (REPO / pkg).rglob("*.py")
        if _imports(f) & forbidden
    }
    assert not bad, f"{pkg} imports what it must not: {bad}"


@pytest.mark.parametrize("module", ["edge", "edge.__main__", "shared", "shared.transport", "shared.view"])
def test_light_imports_load_neither_torch_nor_pybullet(module: str) -> None:
    code = (
        f"import sys, importlib, pkgutil, {module.split('.')[0]} as root\n"
        f"importlib.import_module('{module}')\n"
        "for m in pkgutil.walk_packages(root.__path__, root.__name__ + '.'):\n"
        "    importlib.import_module(m.name)\n"
        "heavy = [m for m in ('torch', 'pybullet') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"importing {module} loaded {out.stdout.strip()}"
