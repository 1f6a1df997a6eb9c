"""compose.yaml, checked statically (every command is a real invocation of this project's CLI,
every endpoint consistent) and run as processes (no container engine here): the router from
deploy/zenoh/router.json5 as a Python session in router mode, the ``sim`` and ``gcs`` services
with their exact commands, only the router's address and two test flags changed."""

from __future__ import annotations

import argparse
import json
import signal
import time
from pathlib import Path
from typing import Any

import yaml
import zenoh

from shared.keys import Keyspace
from shared.messages import Event, now_ns
from shared.transport import ZenohOptions, keyspace_from_args, open_session, wait_until
from tests.conftest import REPO, Procs, free_port
from tests.edge.conftest import TestPilot

COMPOSE = REPO / "compose.yaml"


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def _parse(command: list[str]) -> argparse.Namespace:
    """Parse a service's command (after ``python -m``) with that program's own parser."""
    prog, rest = command[0], command[1:]
    if prog == "edge":
        from edge.__main__ import build_parser

        return build_parser().parse_args(rest)
    if prog == "sim":
        import sim.__main__ as sim_main

        if rest and rest[0] == "worker":
            from sim import worker

            p = sim_main._base("python -m sim worker", None)
            worker.add_arguments(p)
            ns = p.parse_args(rest[1:])
            ns.program = "sim worker"
            return ns
        p = sim_main.build_tello_parser() if "--tello" in rest else sim_main.build_parser()
        return p.parse_args(rest)
    if prog == "gcs":
        from gcs.__main__ import build_parser as gcs_parser

        return gcs_parser().parse_args(rest)
    raise AssertionError(f"{command}: not a mavnav program")


def _profiles(svc: dict[str, Any]) -> set[str]:
    return set(svc.get("profiles", ["default"]))


def test_compose_commands_are_real_invocations_and_endpoints_agree() -> None:
    doc = _compose()
    services: dict[str, dict[str, Any]] = doc["services"]
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    conf_path = router["command"][router["command"].index("-c") + 1]
    (volume,) = [v for v in router["volumes"] if v.endswith(f":{conf_path}:ro")]
    host_file = REPO / volume.split(":")[0]
    conf = zenoh.Config.from_file(str(host_file))
    (listen,) = json.loads(conf.get_json("listen/endpoints"))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    router_port = int(listen.rsplit(":", 1)[1])
    published = {int(p.split(":")[0]): int(p.split(":")[1]) for p in router["ports"]}
    assert published.get(router_port) == router_port, (
        "the router's port must be published for host-network services"
    )
    assert (REPO / "deploy" / "Dockerfile").is_file()

    parsed: dict[str, argparse.Namespace] = {}
    for name, svc in services.items():
        if name == "router":
            continue
        assert svc["image"] == "mavnav:latest" and svc["build"]["dockerfile"] == "deploy/Dockerfile"
        ns = parsed[name] = _parse(svc["command"])
        if "--tello" in svc["command"]:
            continue  # the emulator speaks UDP only (no Zenoh peers to reach)
        zo = ZenohOptions.from_args(ns)
        assert not zo.multicast, f"{name}: multicast scouting must be off"
        host_net = svc.get("network_mode") == "host"
        want = f"tcp/{'127.0.0.1' if host_net else 'router'}:{router_port}"
        assert zo.connect == [want], f"{name}: connects to {zo.connect}, expected {want}"
        assert zo.mode == "client"

    def same_profile(a: str, b: str) -> bool:
        return bool(_profiles(services[a]) & _profiles(services[b])) or "default" in _profiles(services[b])

    # Every pilot flies a vehicle that something in its profile serves.
    for name, ns in parsed.items():
        if services[name]["command"][:2] == ["gcs", "fly"]:
            servers = [
                n
                for n, o in parsed.items()
                if services[n]["command"][0] in ("sim", "edge")
                and "--tello" not in services[n]["command"]
                and services[n]["command"][1:2] != ["worker"]
                and keyspace_from_args(o).vehicle == keyspace_from_args(ns).vehicle
                and same_profile(name, n)
            ]
            assert servers, (
                f"{name} flies {keyspace_from_args(ns).vehicle}, which no service of its profile serves"
            )
    # The SITL edge points at the emulator service, on the emulator's ports.
    edge, emu = parsed["edge-sitl"], parsed["sim-tello"]
    assert edge.tello_ip == "sim-tello" and edge.tello_cmd_port == emu.tello_cmd_port
    assert (edge.tello_state_port, edge.tello_video_port) == (emu.tello_state_port, emu.tello_video_port)
    # The drone edge sits on the host network, next to the real Tello.
    assert services["edge"].get("network_mode") == "host" and parsed["edge"].tello_ip == "192.168.10.1"
    # Both edges fly a Tello on another host over this plain-TCP router: they must say --insecure.
    assert parsed["edge"].insecure and parsed["edge-sitl"].insecure
    # The trainer's pool is the workers' pool, and the workers scale.
    assert parsed["trainer"].pool == parsed["worker"].pool
    assert services["worker"]["deploy"]["replicas"] >= 1


def test_compose_default_profile_runs_as_processes(procs: Procs, tmp_path: Path) -> None:
    services = _compose()["services"]
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = REPO / "deploy" / "zenoh" / "router.json5"
    router = open_session(ZenohOptions(mode="router", config_file=conf, listen=[ep], multicast=False))
    keys = Keyspace(vehicle=_parse(services["sim"]["command"]).vehicle)
    watch = TestPilot(router, keys)

    def cmd(name: str, extra: list[str]) -> list[str]:
        c = [a.replace("tcp/router:7447", ep) for a in services[name]["command"]]
        return ["-m", *c, *extra]

    try:
        # Test-only flags: simulator depth (the student would cost this test its CPU) and an output folder.
        procs.start(*cmd("sim", ["--publish-depth"]), name="sim")
        pilot = procs.start(*cmd("gcs", ["--depth", "sim-truth", "--out", str(tmp_path / "fly")]), name="gcs")

        def on_ground_or_none() -> bool:
            st = watch.newest_state()
            return st is None or not st.flying

        def pose() -> list[float] | None:
            st = watch.newest_state()
            return None if st is None else st.pose_m

        assert wait_until(lambda: pose() is not None, 60.0), Procs.output(pilot)[-2000:]
        assert wait_until(lambda: not on_ground_or_none(), 60.0), Procs.output(pilot)[-2000:]
        p0 = pose()
        assert p0 is not None

        def moved() -> float:
            p = pose()
            return 0.0 if p is None else ((p[0] - p0[0]) ** 2 + (p[1] - p0[1]) ** 2) ** 0.5

        assert wait_until(lambda: moved() > 0.3, 40.0), Procs.output(pilot)[-2000:]
        # kill -9 of the pilot on the simulator path: the simulator must hover, then land.
        cut, t_cut = now_ns(), time.monotonic()
        pilot.send_signal(signal.SIGKILL)

        def speed() -> float:
            st = watch.newest_state()
            return 1e9 if st is None else max(abs(v) for v in st.vel_cm_s)

        assert wait_until(lambda: speed() < 10, 1.5), "the simulator kept moving after the pilot died"

        def land_event() -> Event | None:
            return next(
                (
                    e
                    for e in list(watch.events)
                    if e.stamp_ns > cut and e.code == "land" and e.cause == "pilot_lost"
                ),
                None,
            )

        # The pilot-loss rule (shared.failsafe, as on the edge): land 5 s after the pilot went.
        assert wait_until(lambda: land_event() is not None, max(0.1, 6.0 - (time.monotonic() - t_cut))), [
            e.text for e in list(watch.events) if e.stamp_ns > cut
        ]
        land = land_event()
        assert land is not None and land.origin == "sim"
        assert any(
            e.code == "hover" and e.cause == "pilot_lost" for e in list(watch.events) if e.stamp_ns > cut
        )
        st = watch.newest_state()
        # Then on the ground after the descent (0.5 m/s from wherever the pilot left it). A bound, not
        # a target: a loaded CI box runs the simulator's clock slower than real time (it once
        # needed more than 2 s beyond the descent at load 8), so half as long again plus 5 s.
        descent_s = 5.0 + 1.5 * (st.height_cm / 100.0 / 0.5 if st is not None else 6.0)

        def on_ground() -> bool:
            st = watch.newest_state()
            return st is not None and not st.flying

        assert wait_until(on_ground, descent_s), watch.newest_state()
    finally:
        watch.close()
        router.close()
