"""The Tello emulator (sim/tello.py) seen by a bare UDP client speaking the SDK, as any Tello
client would: replies, refusals, timing, state datagrams, video datagrams, auto-land."""

from __future__ import annotations

import itertools
import socket
import time
from collections.abc import Iterator

import pytest

from edge.tello import parse_state_fields
from shared.transport import wait_until
from sim.tello import EmulatorConfig, OpenSpace, TelloEmulator, pattern_renderer
from sim.vehicle import Vehicle, VehicleConfig
from tests.conftest import free_port


class Bare:
    """A minimal SDK client: one command socket, a state socket and a video socket."""

    def __init__(self, port: int, state_port: int, video_port: int) -> None:
        self.port = port
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.state = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.state.bind(("127.0.0.1", state_port))
        self.video = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.video.bind(("127.0.0.1", video_port))
        for s in (self.cmd, self.state, self.video):
            s.settimeout(3.0)

    def ask(self, text: str, timeout_s: float = 3.0) -> str | None:
        self.cmd.settimeout(timeout_s)
        self.cmd.sendto(text.encode(), ("127.0.0.1", self.port))
        try:
            return self.cmd.recv(2048).decode()
        except TimeoutError:
            return None

    def close(self) -> None:
        for s in (self.cmd, self.state, self.video):
            s.close()


@pytest.fixture
def emu() -> Iterator[tuple[TelloEmulator, Bare, Vehicle]]:
    ports = [free_port(socket.SOCK_DGRAM) for _ in range(3)]
    veh = Vehicle(OpenSpace(), VehicleConfig(auto_land_s=2.0))
    cfg = EmulatorConfig(
        cmd_port=ports[0],
        state_port=ports[1],
        video_port=ports[2],
        bind_ip="127.0.0.1",
        render_size=(160, 120),
    )
    e = TelloEmulator(veh, pattern_renderer(veh, (160, 120)), cfg).start()
    client = Bare(ports[0], ports[1], ports[2])
    yield e, client, veh
    client.close()
    e.stop()


def test_sdk_replies_refusals_and_timing(emu: tuple[TelloEmulator, Bare, Vehicle]) -> None:
    _, c, veh = emu
    assert c.ask("battery?", 0.3) is None  # nothing before SDK mode
    assert c.ask("command") == "ok"
    assert c.ask("battery?") == "100"
    assert c.ask("sdk?") == "20"
    assert c.ask("forward 50") == "error Not flying"
    assert (c.ask("forward 5") or "").startswith("error")  # 20..500 cm
    assert (c.ask("cw 400") or "").startswith("error")
    assert (c.ask("go 10 10 10 50") or "").startswith("error")  # all inside -20..20
    assert (c.ask("flip l") or "").startswith("error")
    assert (c.ask("dance") or "").startswith("unknown command")
    t0 = time.monotonic()
    assert c.ask("takeoff", 10.0) == "ok"
    assert time.monotonic() - t0 > 0.5, "takeoff's ok must come when the climb ends"
    assert c.ask("rc 0 50 0 0", 0.3) is None  # rc is never answered
    t0 = time.monotonic()
    assert c.ask("forward 50", 10.0) == "ok"
    assert time.monotonic() - t0 > 0.4
    assert c.ask("speed 200") == "error out of range 10..100"
    assert veh.flying
    # 2 s (15 s on the drone) without a command: it lands by itself.
    deadline = time.monotonic() + 6.0
    while veh.flying and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not veh.flying


def test_state_at_10hz_and_h264_datagrams(emu: tuple[TelloEmulator, Bare, Vehicle]) -> None:
    _, c, _ = emu
    assert c.ask("command") == "ok"
    t0 = time.monotonic()
    datagrams = [c.state.recv(2048) for _ in range(11)]
    rate = 10 / (time.monotonic() - t0)
    assert 7 <= rate <= 13
    f = parse_state_fields(datagrams[-1])
    assert datagrams[-1].endswith(b";\r\n")
    for key in ("mid", "mpry", "pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph",
                "tof", "h", "bat", "baro", "time", "agx", "agy", "agz"):  # fmt: skip
        assert key in f
    assert float(f["agz"]) == pytest.approx(-1000, abs=50)
    assert c.ask("streamon") == "ok"
    sizes = [len(c.video.recv(2048)) for _ in range(60)]
    assert max(sizes) <= 1460 and min(sizes) < 1460


def test_scheduled_video_stalls_and_their_flag() -> None:
    import argparse

    from sim.tello import video_stall_arg

    assert video_stall_arg("2:1.5") == (2.0, 1.5) and video_stall_arg("0:streamon") == (0.0, None)
    for bad in ("2", "x:1", "1:0", "-1:2", "1:forever"):
        with pytest.raises(argparse.ArgumentTypeError):
            video_stall_arg(bad)
    ports = [free_port(socket.SOCK_DGRAM) for _ in range(3)]
    veh = Vehicle(OpenSpace())
    cfg = EmulatorConfig(
        cmd_port=ports[0], state_port=ports[1], video_port=ports[2], bind_ip="127.0.0.1",
        render_size=(160, 120), video_stalls=((0.3, 1.0), (2.0, None)),
    )  # fmt: skip
    e = TelloEmulator(veh, pattern_renderer(veh, (160, 120)), cfg).start()
    c = Bare(ports[0], ports[1], ports[2])
    try:
        assert c.ask("command") == "ok" and c.ask("streamon") == "ok"
        # Video, then nothing for about 1 s while state goes on, then video again.
        c.video.settimeout(0.2)
        arrivals: list[float] = []
        states0 = e.states_sent
        end = time.monotonic() + 1.8
        while time.monotonic() < end:
            try:
                c.video.recv(2048)
                arrivals.append(time.monotonic())
            except TimeoutError:
                pass
        gaps = [b - a for a, b in itertools.pairwise(arrivals)]
        assert 0.8 <= max(gaps) <= 1.3, max(gaps)
        assert e.states_sent - states0 >= 14  # state was never paused (10 Hz)
        # The second stall lasts until streamon is sent again.
        assert e.video_stalls and wait_until(lambda: len(e.video_stalls) == 2, 3.0)
        assert e.video_stalls[-1][1] is None
        assert c.ask("streamon") == "ok"
        assert e.video_stalls[-1][1] is not None and e.frames_withheld > 0
    finally:
        c.close()
        e.stop()


def test_tello_emulator_takes_only_the_flags_it_uses() -> None:
    """``python -m sim --tello`` refuses the node's camera and pacing flags instead of ignoring
    them, and its help states the defaults the code has."""
    import subprocess
    import sys

    from sim.__main__ import build_tello_parser

    p = build_tello_parser()
    a = p.parse_args(["--tello", "--arena", "warehouse", "--start-index", "2", "--publish-depth"])
    assert (a.arena, a.start_index, a.publish_depth, a.depth_dtype) == ("warehouse", 2, True, "float16")
    assert a.tello_cmd_port == 8889 and a.tello_fps == 30.0
    for flag in (["--rate", "5"], ["--camera-size", "160x120"], ["--no-realtime"], ["--pilot-hover-s", "2"]):
        r = subprocess.run(
            [sys.executable, "-m", "sim", "--tello", *flag], capture_output=True, text=True, timeout=60
        )
        errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
        assert r.returncode == 2 and len(errors) == 1 and flag[0] in errors[0], r.stderr
        assert "Traceback" not in r.stderr
    help_text = " ".join(p.format_help().split())
    assert "(default: hallway)" in help_text and "--tello-video-stall" in help_text
