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
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from shared.keys import Keyspace
from shared.messages import LandCmd, RcCmd, TakeoffCmd, now_ns
from shared.tello_link import TelloPorts
from shared.transport import PeerTimeout, ZenohOptions, open_session, wait_for_peers, wait_until
from tests.conftest import REPO, Procs, free_port
from tests.edge.conftest import TestPilot
from tests.edge.udp_proxy import LossyProxy

from .conftest import udp_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")

SCRIPT = REPO / "deploy" / "zenoh-secure" / "make-certs.sh"
KEYS = Keyspace()


def _make(dirname: Path) -> Path:
    subprocess.run(["bash", str(SCRIPT), str(dirname)], check=True, capture_output=True, timeout=60)
    return dirname


def _router(certs: Path, ep: str) -> zenoh.Session:
    """The secure router (its rendered config from make-certs.sh), listening on ``ep``."""
    return open_session(
        ZenohOptions(mode="router", listen=[ep], multicast=False, config_file=certs / "router.json5")
    )


def _client(certs: Path, role: str, ep: str, mode: str = "client") -> zenoh.Session:
    return open_session(
        ZenohOptions(mode=mode, connect=[ep], multicast=False, config_file=certs / f"{role}.json5")
    )


def test_only_pilot_and_operator_may_command_and_bad_certs_fail_loudly(procs: Procs, tmp_path: Path) -> None:
    certs, rogue = _make(tmp_path / "certs"), _make(tmp_path / "rogue")
    assert not list(REPO.glob("deploy/zenoh-secure/*.pem")), "no certificate may live in the repository"
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _router(certs, ep)
    sessions: list[zenoh.Session] = []
    closers: list[Callable[[], None]] = []
    try:
        ports = TelloPorts.free()
        tello = ports.flags()
        procs.start(
            "-m", "sim", "--tello", "--tello-world", "open", "--tello-bind", "127.0.0.1", *tello, name="emu"
        )
        # What reaches the drone is counted independently, by a UDP proxy on the command link.
        proxy = LossyProxy(("127.0.0.1", ports.cmd))
        closers.append(proxy.close)
        via_proxy = ports.flags(cmd=proxy.port)
        secure = ["--no-multicast", "--zenoh-mode", "client", "--connect", ep]
        edge = procs.start(
            "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", "--no-video", *via_proxy,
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
        assert proxy.sent_up("takeoff") == 0, "an intruder's takeoff reached the drone"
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
        assert proxy.sent_up("land") == 0, "an intruder's land reached the drone"
        sticks = [t for t in proxy.up_texts() if t.startswith("rc ") and t != "rc 0 0 0 0"]
        assert not sticks, f"an intruder's sticks reached the drone: {sticks}"
        assert proxy.sent_up("takeoff") == 1  # the pilot's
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
        for close in closers:
            close()
        router.close()


def test_each_identity_may_put_and_declare_exactly_what_the_table_says(tmp_path: Path) -> None:
    """The router's rules come from one table (shared/acl.py). Every identity puts on every
    vehicle key and declares every role's liveliness token; a ``gcs`` identity (which may receive
    everything, and so records everything) sees exactly the allowed ones."""
    from shared.acl import TABLE, VEHICLE
    from shared.acl import main as acl_main

    assert acl_main(["--check"]) == 0, "router.json5 differs from shared/acl.py"
    certs = _make(tmp_path / "certs")
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _router(certs, ep)
    sessions: list[zenoh.Session] = []
    try:
        observer = _client(certs, "gcs", ep)
        sessions.append(observer)
        wait_for_peers(observer, 5.0, "the secure router")
        vid = "acl"
        got: set[tuple[str, str]] = set()
        tokens: set[str] = set()
        observer.declare_subscriber(
            f"mav/{vid}/**", lambda s: got.add((str(s.key_expr), s.payload.to_bytes().decode()))
        )
        observer.liveliness().declare_subscriber(
            f"mav/{vid}/alive/*", lambda s: tokens.add(str(s.key_expr)), history=True
        )
        leaves = [
            "camera", "state", "event/edge", "event/sim", "event/pilot", "event/operator", "event/gcs",
            "cmd/pilot", "cmd/operator", "heartbeat", "decision", "depth", "sim/truth", "sim/map",
        ]  # fmt: skip
        roles = ["edge", "sim", "pilot", "operator", "gcs"]
        held = []
        for ident in TABLE:
            s = _client(certs, ident, ep)
            sessions.append(s)
            wait_for_peers(s, 5.0, "the secure router")
            for role in roles:
                held.append(s.liveliness().declare_token(f"mav/{vid}/alive/{role}"))
        time.sleep(1.0)  # routes and declarations settle; then every identity puts on every key
        for _round in range(3):
            for ident, s in zip(TABLE, sessions[1:], strict=True):
                for leaf in leaves:
                    s.put(f"mav/{vid}/{leaf}", ident)
            time.sleep(0.3)

        def allowed(ident: str, leaf: str) -> bool:
            key = zenoh.KeyExpr(f"mav/{vid}/{leaf}")
            return any(zenoh.KeyExpr(f"{VEHICLE}/{k}").includes(key) for k in TABLE[ident].put)

        want = {(f"mav/{vid}/{leaf}", ident) for ident in TABLE for leaf in leaves if allowed(ident, leaf)}
        assert wait_until(lambda: want <= got, 10.0), sorted(want - got)
        time.sleep(0.5)
        assert got == want, sorted(got - want)  # e.g. gcs faking a camera frame, the pilot a state
        # A token on a role's key from an identity not allowed it (gcs posing as the pilot) is
        # refused; which identity holds an allowed one cannot be told from the key, so the check
        # is on the set: every role's token is up because its own identity declared it.
        assert wait_until(lambda: {f"mav/{vid}/alive/{r}" for r in roles} <= tokens, 10.0), tokens
        for h in held:
            h.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
        router.close()


def test_forged_liveliness_is_refused(tmp_path: Path) -> None:
    """``gcs`` may not declare the pilot's liveliness (a fake pilot would keep the failsafes quiet)."""
    certs = _make(tmp_path / "certs")
    ep = f"tls/127.0.0.1:{free_port()}"
    router = _router(certs, ep)
    sessions: list[zenoh.Session] = []
    try:
        watcher, forger = _client(certs, "sim", ep), _client(certs, "gcs", ep)
        sessions += [watcher, forger]
        for s in sessions:
            wait_for_peers(s, 5.0, "the secure router")
        seen: set[str] = set()
        watcher.liveliness().declare_subscriber(
            "mav/forge/alive/*", lambda s: seen.add(str(s.key_expr)), history=True
        )
        fake = forger.liveliness().declare_token("mav/forge/alive/pilot")
        own = forger.liveliness().declare_token("mav/forge/alive/gcs")
        assert wait_until(lambda: "mav/forge/alive/gcs" in seen, 10.0), seen
        time.sleep(1.0)
        assert "mav/forge/alive/pilot" not in seen, seen
        fake.undeclare()
        own.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
        router.close()
