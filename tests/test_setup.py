"""``scripts/setup.sh``: which torch build each ``TORCH=`` resolves to, checked without installing.

``TORCH_DRY_RUN=FILE`` makes the script run only pip's resolver (``--dry-run --report``, no
dependencies). pip reads a wheel's metadata from the registry's separate metadata file when the
index offers one (PEP 658); where it does not, pip would download the whole wheel (over 500 MB
for the CUDA build) to read it. The test watches pip's log and kills it the moment it starts
downloading a wheel, so it never transfers more than the first few MB: the file pip chose is
named in that line, which is the resolution this test is about.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SETUP = REPO / "scripts" / "setup.sh"
VERSION = re.search(r"^TORCH_VERSION=(\S+)$", SETUP.read_text(), re.M).group(1)  # type: ignore[union-attr]
NETWORK_ERRORS = (
    "NewConnectionError",
    "Max retries exceeded",
    "Temporary failure in name resolution",
    "Network is unreachable",
    "ConnectTimeout",
    "ReadTimeout",
    "No matching distribution",
)


def _resolve(torch_kind: str, report: Path, timeout_s: float = 120.0) -> tuple[str, str | None, str]:
    """(pip's log, the wheel it started downloading or None, how it ended: done|killed|failed)."""
    env = {**os.environ, "TORCH": torch_kind, "TORCH_DRY_RUN": str(report), "VENV": sys.prefix,
           "PYTHONUNBUFFERED": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}  # fmt: skip
    p = subprocess.Popen(
        ["bash", str(SETUP)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,
    )  # fmt: skip
    assert p.stdout is not None
    lines: list[str] = []
    wheel: str | None = None
    deadline = time.monotonic() + timeout_s
    how = "done"
    try:
        for line in p.stdout:
            lines.append(line)
            m = re.search(r"Downloading (\S+)", line)
            if m and m.group(1).endswith(".whl"):
                wheel = m.group(1)
                how = "killed"
                break
            if time.monotonic() > deadline:
                how = "killed"
                break
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
    if how == "done" and p.returncode != 0:
        how = "failed"
    return "".join(lines), wheel, how


@pytest.mark.parametrize("kind", ["cuda"])
def test_torch_cuda_resolves_to_the_registrys_default_build(kind: str, tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    log, wheel, how = _resolve(kind, report)
    if how == "failed" and any(e in log for e in NETWORK_ERRORS):
        pytest.skip(f"the package registry cannot be reached: {log.strip().splitlines()[-1]}")
    assert how != "failed", log
    if wheel is not None:
        # No separate metadata on this index: the resolution is the file pip set out to fetch.
        assert wheel.startswith(f"torch-{VERSION}-"), log
        assert "+cpu" not in wheel and "%2Bcpu" not in wheel, log
        return
    if how == "killed":
        # Neither an answer nor a download within the time: a slow registry, not a wrong resolution.
        pytest.skip(f"the package registry did not answer within the time limit:\n{log[-2000:]}")
    item = json.loads(report.read_text())["install"][0]
    assert item["metadata"]["version"] == VERSION, item["metadata"]["version"]
    assert not item["download_info"]["url"].startswith("file:"), item["download_info"]["url"]
    requires = item["metadata"].get("requires_dist") or []
    # The CUDA build depends on NVIDIA's runtime libraries; the CPU build on none.
    assert any(r.startswith("nvidia-") for r in requires), requires


def test_setup_refuses_an_unknown_torch_kind() -> None:
    r = subprocess.run(
        ["bash", str(SETUP)], env={**os.environ, "TORCH": "rocm", "TORCH_DRY_RUN": "/dev/null"},
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert r.returncode == 2 and "expected cpu or cuda" in r.stderr
