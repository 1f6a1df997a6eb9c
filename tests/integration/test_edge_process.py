"""``python -m edge`` as a process between a test pilot (a real Zenoh session) and the emulator
process: a flood of malformed commands, and the drone link cut (emulator killed) and restored."""

from __future__ import annotations

import json
import signal

from shared.keys import Keyspace
from shared.messages import RcCmd, TakeoffCmd, now_ns
from shared.transport import wait_until
from tests.conftest import Procs
from tests.edge.conftest import TestPilot

from .conftest import FrameCounter, Router
from .test_sitl import start_sitl

KEYS = Keyspace()

JUNK = [
    b"",
    b"\x00\xff" * 40,
    b"{",
    b"null",
    b'{"kind": "rc"}',
    json.dumps({"kind": "rc", "lr": 0, "fb": 900, "ud": 0, "yaw": 0, "ttl_ms": 300}).encode(),
    json.dumps({"kind": "move", "op": "sideways", "cm": 50}).encode(),
    json.dumps({"kind": "move", "op": "cw", "deg": 720}).encode(),
    json.dumps({"kind": "go", "x": 0, "y": 0, "z": 0, "speed": 50}).encode(),
    json.dumps({"v": 7, "kind": "takeoff"}).encode(),
    json.dumps({"kind": "land", "source": "hacker"}).encode(),
    b"[" * 5000,
]


def test_malformed_flood_and_drone_link_cut_and_restored(procs: Procs, router: Router) -> None:
    pilot = TestPilot(router.session, KEYS)
    frames = FrameCounter(router.session, KEYS)
    try:
        rig = start_sitl(procs, router, ["--link-timeout-s", "0.5"])
        edge = rig["edge"]
        pilot.alive()
        pilot.heartbeat()
        pilot.wait_event("link_up", "drone state arriving", 30.0)
        assert wait_until(lambda: frames.count > 5, 20.0), "no video"
        pilot.send(TakeoffCmd())
        pilot.wait_event("took_off", "", 20.0)
        # A flood of garbage with valid commands inside: the valid ones act, nothing crashes.
        yaw0 = pilot.newest_state().yaw_deg  # type: ignore[union-attr]
        for i in range(3000):
            pilot.put_raw(JUNK[i % len(JUNK)])
            if i % 500 == 250:
                pilot.send(RcCmd(yaw=80, ttl_ms=800))
        assert wait_until(lambda: abs(pilot.newest_state().yaw_deg - yaw0) > 20, 10.0)  # type: ignore[union-attr]
        pilot.send(RcCmd(ttl_ms=300))
        assert edge.poll() is None and rig["emu"].poll() is None
        assert sum(1 for e in pilot.events if e.code == "refused") >= 1
        # The drone link is cut (the emulator dies) and comes back (restarted on the same ports).
        cut = now_ns()
        rig["emu"].send_signal(signal.SIGKILL)
        rig["emu"].wait(5)
        pilot.wait_event("link_lost", "drone link silent", 5.0, since_ns=cut)
        procs.start(*rig["emu_args"], name="emulator2")
        pilot.wait_event("link_up", "drone link back", 30.0, since_ns=cut)
        pilot.wait_event("link_up", "SDK mode", 10.0, since_ns=cut)
        # The restarted "drone" is on the ground: the edge notices rather than believing it flies.
        pilot.wait_event("landed", "", 10.0, since_ns=cut)
        n = frames.count
        assert wait_until(lambda: frames.count > n + 5, 20.0), "video did not resume"
        assert edge.poll() is None, Procs.output(edge)[-2000:]
    finally:
        frames.close()
        pilot.close()


def test_a_taken_video_port_is_refused_in_one_line_not_shared(router: Router) -> None:
    import socket
    import subprocess
    import sys

    from tests.conftest import REPO

    from .conftest import udp_port

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port = udp_port()
    taken.bind(("127.0.0.1", port))  # another receiver holds it (no SO_REUSEADDR)
    try:
        r = subprocess.run(
            [sys.executable, "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1",
             "--tello-cmd-port", str(udp_port()), "--tello-state-port", str(udp_port()),
             "--tello-video-port", str(port), *router.flags()],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        taken.close()
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"UDP port {port} on 127.0.0.1 is already in use" in r.stderr
    assert "Traceback" not in r.stderr


def test_edge_refuses_a_remote_tello_without_the_secure_profile_unless_insecure(procs: Procs) -> None:
    """An edge whose Tello is not on this machine, on an unsecured Zenoh session, starts only with
    ``--insecure`` (a host name counts as remote)."""
    for ip in ("192.0.2.1", "tello.example"):
        p = procs.start("-m", "edge", "--tello-ip", ip, "--no-multicast", name="edge-open")
        assert Procs.wait_exit(p, 30) == 2, Procs.output(p)
        assert "--insecure" in Procs.output(p) and "secure profile" in Procs.output(p)
