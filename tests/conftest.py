"""Fixtures shared by every test: free ports, real Zenoh sessions on loopback, real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from shared.transport import ZenohOptions, free_port, open_session, wait_for_peers

REPO = Path(__file__).resolve().parents[1]


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A test's publisher whose every sample reaches a live subscriber (BLOCK): the tests judge
    what the receiver does with each sample sent. With Zenoh's default (DROP) a loaded machine's
    send queue discards some before they leave (seen in CI: a 5 MB poison heartbeat), which is not
    the receiver's doing."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


@pytest.fixture
def zenoh_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def zenoh_flags(endpoint: str, listen: bool) -> list[str]:
    """CLI flags for a child process: scouting off, explicit endpoint."""
    return ["--no-multicast", "--listen" if listen else "--connect", endpoint]


@pytest.fixture
def hub(zenoh_endpoint: str) -> Iterator[zenoh.Session]:
    """A test session that listens on a free loopback port; child processes --connect to it."""
    s = open_session(ZenohOptions(listen=[zenoh_endpoint], multicast=False))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def zenoh_pair(zenoh_endpoint: str) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two real sessions on loopback with scouting off, connected by an explicit endpoint."""
    a = open_session(ZenohOptions(listen=[zenoh_endpoint], multicast=False))
    b = open_session(ZenohOptions(connect=[zenoh_endpoint], multicast=False))
    try:
        wait_for_peers(b, 5.0)
        yield a, b
    finally:
        b.close()
        a.close()


class Procs:
    """Starts real child processes (``python -m ...``) and always cleans them up."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(
        self, *args: str, env: dict[str, str] | None = None, name: str = "proc", cwd: Path = REPO
    ) -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"{name}-{len(self.procs)}.log", "wb")  # noqa: SIM115 - closed with the process
        # PYTHONFAULTHANDLER: a child that hangs can be made to print every thread's stack (wait_exit).
        full_env = {
            **os.environ,
            "PYTHONUNBUFFERED": "1",
            "PYTHONFAULTHANDLER": "1",
            "OMP_NUM_THREADS": "1",
            **(env or {}),
        }
        p = subprocess.Popen(
            [sys.executable, *args], cwd=cwd, stdout=log, stderr=subprocess.STDOUT, env=full_env
        )
        p.log_path = log.name  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    @staticmethod
    def output(p: subprocess.Popen[bytes]) -> str:
        return Path(p.log_path).read_text(errors="replace")  # type: ignore[attr-defined]

    @staticmethod
    def wait_exit(p: subprocess.Popen[bytes], timeout_s: float) -> int:
        """The child's exit code; a child still running after ``timeout_s`` fails the test.

        Before it fails, the hung child gets SIGABRT: Python's fault handler then writes every
        thread's stack into its log, so the failure says where it hung, not only that it did.
        """
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGABRT)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
            pytest.fail(f"{p.args!r} still running after {timeout_s:g} s; its log:\n{Procs.output(p)}")

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)
                    p.terminate()
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)


def children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (from /proc: their parent field)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    pr = Procs(tmp_path)
    try:
        yield pr
    finally:
        pr.stop_all()
