from __future__ import annotations

import time

import pytest
import zenoh

from shared.keys import ROLES, Keyspace, TrainKeys
from shared.transport import Presence, ZenohOptions, keyspace_from_args, wait_until
from tests.conftest import Procs


def test_keyspace_defaults_and_configurable() -> None:
    k = Keyspace()
    assert k.camera() == "mav/mav0/camera" and k.cmd("pilot") == "mav/mav0/cmd/pilot"
    assert k.cmd("operator") == "mav/mav0/cmd/operator" and k.event("edge") == "mav/mav0/event/edge"
    assert k.cmd_source("mav/mav0/cmd/operator") == "operator" and k.cmd_source("mav/mav0/cmd") is None
    assert k.event_origin("mav/mav0/event/sim") == "sim" and k.event_origin("mav/mav1/event/sim") is None
    with pytest.raises(ValueError):
        k.cmd("hacker")
    assert k.heartbeat() == "mav/mav0/heartbeat" and k.alive("pilot") == "mav/mav0/alive/pilot"
    assert Keyspace(vehicle="tello7", prefix="lab").state() == "lab/tello7/state"
    assert set(ROLES) == {"edge", "sim", "pilot", "gcs", "operator"}
    assert k.role_of(k.alive("edge")) == "edge" and k.leaf(k.decision()) == "decision"
    t = TrainKeys("p1")
    assert t.step(3) == "train/p1/worker/3/step" and t.alive(3) == "train/p1/alive/3"
    assert t.worker_of(t.alive(12)) == 12
    for bad in ("a/b", "*", "x y", ""):
        with pytest.raises(ValueError):
            Keyspace(vehicle=bad)
    with pytest.raises(ValueError):
        k.alive("pilot2")  # type: ignore[arg-type]


# A real process that declares a liveliness token and then waits to be killed.
CHILD = """
import sys, time
from shared.keys import Keyspace
from shared.transport import ZenohOptions, declare_alive, open_session, wait_for_peers
s = open_session(ZenohOptions(connect=[sys.argv[1]], multicast=False))
wait_for_peers(s, 10)
tok = declare_alive(s, Keyspace(), "sim")
print("ready", flush=True)
while True:
    time.sleep(1)
"""


def test_liveliness_token_disappears_within_a_second_of_kill(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace()
    pres = Presence(hub, keys.alive_any())
    p = procs.start("-c", CHILD, zenoh_endpoint, name="token")
    assert pres.wait_for(lambda s: keys.alive("sim") in s, 20.0), Procs.output(p)
    t0 = time.monotonic()
    p.kill()
    assert pres.wait_for(lambda s: keys.alive("sim") not in s, 5.0)
    assert time.monotonic() - t0 < 1.0
    p.wait(5)
    assert wait_until(lambda: not pres.alive(), 1.0)
    pres.close()


def test_flags_parse_on_all_programs() -> None:
    import edge.__main__ as em
    import gcs.__main__ as gm
    import sim.__main__ as sm

    flags = [
        "--listen",
        "tcp/127.0.0.1:7447",
        "--connect",
        "tcp/127.0.0.1:7448",
        "--connect",
        "tcp/127.0.0.1:7449",
        "--no-multicast",
        "--vehicle",
        "v9",
    ]
    for parser in (em.build_parser(), sm.build_parser()):
        a = parser.parse_args(flags)
        zo = ZenohOptions.from_args(a)
        assert zo.connect == ["tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"] and not zo.multicast
        assert keyspace_from_args(a) == Keyspace(vehicle="v9")
    a = gm.build_parser().parse_args(["fly", *flags])
    zo = ZenohOptions.from_args(a)
    assert zo.listen == ["tcp/127.0.0.1:7447"] and zo.mode == "peer" and zo.config_file is None
    assert keyspace_from_args(a).vehicle == "v9"
    # Zenoh's flags land apart from the program's own: fly's --mode is the command mode.
    a = gm.build_parser().parse_args(["fly", "--mode", "rc", "--zenoh-mode", "client"])
    assert a.mode == "rc" and ZenohOptions.from_args(a).mode == "client"


def test_zenoh_help_states_the_defaults_of_the_code() -> None:
    import re

    import edge.__main__ as em

    text = re.sub(r"\s+", " ", em.build_parser().format_help())
    d, k = ZenohOptions(), Keyspace()
    assert f"--zenoh-mode {{peer,client,router}} Zenoh mode. (default: {d.mode})" in text
    assert f"(default: {k.vehicle})" in text and f"Keyspace prefix. (default: {k.prefix})" in text
    assert "--multicast, --no-multicast" in text


def test_keyspace_of_a_concrete_key() -> None:
    ks = Keyspace.of("lab/tello7/camera")
    assert ks == Keyspace(vehicle="tello7", prefix="lab") and ks.camera() == "lab/tello7/camera"
    assert Keyspace.of("camera") is None and Keyspace.of("a/*/camera") is None
