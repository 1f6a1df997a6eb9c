"""The secure Zenoh profile (deploy/zenoh-secure): mTLS everywhere and access control at the router
so that only the ``pilot`` and ``operator`` identities may put on ``mav/*/cmd``.

Certificates are made at test time by the shipped script (openssl); none is committed. A real edge
process (identity ``edge``) flies the emulator process; the pilot's commands reach it, an
intruder's (a valid certificate of another identity, ``gcs``) do not, and a peer whose certificate
our CA never signed gets no session: loudly (PeerTimeout in peer mode, an error in client mode).
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from shared.keys import Keyspace
from shared.messages import LandCmd, RcCmd, TakeoffCmd, now_ns
from shared.transport import PeerTimeout, ZenohOptions, open_session, wait_for_peers, wait_until
from tests.conftest import REPO, Procs, free_port
from tests.edge.conftest import TestPilot

from .conftest import udp_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")

SCRIPT = REPO / "deploy" / "zenoh-secure" / "make-certs.sh"
KEYS = Keyspace()


def _make(dirname: Path) -> Path:
    subprocess.run(["bash", str(SCRIPT), str(dirname)], check=True, capture_output=True, timeout=60)
    return dirname


def _client(certs: Path, role: str, ep: str, mode: str = "client") -> zenoh.Session:
    return open_session(
        ZenohOptions(mode=mode, connect=[ep], multicast=False, config_file=certs / f"{role}.json5")
    )


def test_only_pilot_and_operator_may_command_and_bad_certs_fail_loudly(procs: Procs, tmp_path: Path) -> None:
    certs, rogue = _make(tmp_path / "certs"), _make(tmp_path / "rogue")
    assert not list(REPO.glob("deploy/zenoh-secure/*.pem")), "no certificate may live in the repository"
    ep = f"tls/127.0.0.1:{free_port()}"
    router = open_session(
        ZenohOptions(mode="router", listen=[ep], multicast=False, config_file=certs / "router.json5")
    )
    sessions: list[zenoh.Session] = []
    try:
        ports = [str(udp_port()) for _ in range(3)]
        tello = ["--tello-cmd-port", ports[0], "--tello-state-port", ports[1], "--tello-video-port", ports[2]]
        procs.start(
            "-m", "sim", "--tello", "--tello-world", "open", "--tello-bind", "127.0.0.1", *tello, name="emu"
        )
        secure = ["--no-multicast", "--zenoh-mode", "client", "--connect", ep]
        edge = procs.start(
            "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", "--no-video", *tello,
            *secure, "--zenoh-config", str(certs / "edge.json5"), name="edge",
        )  # fmt: skip
        pilot_s = _client(certs, "pilot", ep)
        intruder_s = _client(certs, "gcs", ep)
        sessions += [pilot_s, intruder_s]
        for s in sessions:
            wait_for_peers(s, 5.0, "the secure router")
        pilot = TestPilot(pilot_s, KEYS)
        intruder = TestPilot(intruder_s, KEYS)
        pilot.alive()
        pilot.heartbeat()
        pilot.wait_event("link_up", "drone state arriving", 30.0)
        # The intruder (a valid certificate, the wrong identity) cannot make the vehicle take off ...
        t0 = now_ns()
        for _ in range(3):
            intruder.send(TakeoffCmd())
        time.sleep(1.5)  # nothing can arrive: there is no condition to wait for, only its absence
        st = pilot.newest_state()
        assert st is not None and not st.flying and pilot.event_since(t0, "took_off") is None
        # ... but it may read telemetry (the "tools" policy).
        assert wait_until(lambda: intruder.newest_state() is not None, 5.0)
        # The pilot can.
        pilot.send(TakeoffCmd())
        pilot.wait_event("took_off", "", 20.0, since_ns=t0)
        # In flight, the intruder's land and sticks are not obeyed either.
        t1 = now_ns()
        intruder.send(RcCmd(fb=80, ttl_ms=1000))
        intruder.send(LandCmd())
        time.sleep(1.0)
        st = pilot.newest_state()
        assert st is not None and st.flying and max(abs(v) for v in st.vel_cm_s) < 15
        assert pilot.event_since(t1, "landed") is None
        pilot.send(LandCmd())
        pilot.wait_event("landed", "", 20.0, since_ns=t1)
        pilot.close()
        intruder.close()
        # A certificate from another CA: no session. Peer mode opens with zero peers -> PeerTimeout.
        stranger = _client(rogue, "pilot", ep, mode="peer")
        sessions.append(stranger)
        with pytest.raises(PeerTimeout):
            wait_for_peers(stranger, 2.0, "the secure router")
        # Client mode refuses to open at all, and the edge says why and exits.
        with pytest.raises(zenoh.ZError):
            sessions.append(_client(rogue, "pilot", ep))
        bad_edge = procs.start(
            "-m", "edge", "--tello-ip", "127.0.0.1", "--tello-cmd-port", str(udp_port()), "--no-video",
            "--tello-state-port", str(udp_port()), "--tello-video-port", str(udp_port()), *secure,
            "--zenoh-config", str(rogue / "edge.json5"), name="bad-edge",
        )  # fmt: skip
        assert Procs.wait_exit(bad_edge, 30) == 1, Procs.output(bad_edge)
        assert "TLS certificates" in Procs.output(bad_edge)
        assert edge.poll() is None
    finally:
        for s in sessions:
            s.close()
        router.close()
