"""A standard Tello client (djitellopy 2.5) flies the emulator. djitellopy needs opencv-python,
which would overwrite our opencv-python-headless, so it lives in its own environment: set
MAVNAV_DJITELLOPY_PYTHON to that environment's python (e.g. ``python3 -m venv /tmp/djt &&
/tmp/djt/bin/pip install djitellopy``); skipped otherwise. It binds local UDP 8890 and 11111."""

from __future__ import annotations

import os
import socket
import subprocess
from pathlib import Path

import pytest

from tests.conftest import Procs, free_port

PY = os.environ.get("MAVNAV_DJITELLOPY_PYTHON", "")


@pytest.mark.skipif(
    not (PY and Path(PY).exists()), reason="set MAVNAV_DJITELLOPY_PYTHON to a python with djitellopy"
)
def test_djitellopy_flies_the_emulator(procs: Procs) -> None:
    port = free_port(socket.SOCK_DGRAM)
    procs.start("-m", "sim", "--tello", "--tello-world", "open", "--tello-bind", "127.0.0.1",
                "--tello-cmd-port", str(port), name="emu")  # fmt: skip
    script = Path(__file__).with_name("djitellopy_client.py")
    r = subprocess.run([PY, str(script), str(port)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "DJITELLOPY OK" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    assert "frame (720, 960, 3)" in r.stdout
