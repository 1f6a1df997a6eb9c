"""The SDK client against a scripted drone on a real UDP socket: reply matching, no re-sends."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from edge.tello import (
    TelloClient,
    TelloConfig,
    TelloError,
    TelloTimeoutError,
    parse_state,
    parse_state_fields,
)

SAMPLE = (
    b"mid:-1;x:0;y:0;z:0;mpry:0,0,0;pitch:0;roll:5;yaw:-12;vgx:3;vgy:-2;vgz:1;templ:44;temph:47;"
    b"tof:10;h:0;bat:87;baro:17.84;time:0;agx:10.00;agy:-98.00;agz:-988.00;\r\n"
)

#: (command text) -> list of (delay_s, reply) to send back; None: no reply.
Script = Callable[[str], list[tuple[float, str]] | None]


class ScriptedDrone:
    """A fake drone at byte level: a real UDP socket answering per a script (delays allowed)."""

    def __init__(self, script: Script) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.script = script
        self.received: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            text = data.decode()
            self.received.append((time.monotonic(), text))
            for delay, reply in self.script(text) or []:
                threading.Timer(delay, self._send, (reply, addr)).start()

    def _send(self, reply: str, addr: tuple[str, int]) -> None:
        if not self._stop.is_set():
            self.sock.sendto(reply.encode(), addr)

    def unsolicited(self, text: str, addr: tuple[str, int]) -> None:
        self.sock.sendto(text.encode(), addr)

    def close(self) -> None:
        self._stop.set()
        self._t.join(1)
        self.sock.close()


Factory = Callable[[Script], tuple[ScriptedDrone, TelloClient]]


@pytest.fixture
def drone_factory() -> Iterator[Factory]:
    made: list[tuple[ScriptedDrone, TelloClient]] = []

    def make(script: Script) -> tuple[ScriptedDrone, TelloClient]:
        d = ScriptedDrone(script)
        c = TelloClient(
            TelloConfig(ip="127.0.0.1", cmd_port=d.port, local_ip="127.0.0.1", settle_s=0.3)
        ).open()
        made.append((d, c))
        return d, c

    yield make
    for d, c in made:
        c.close()
        d.close()


def test_late_reply_never_answers_the_next_command(
    drone_factory: Factory,
) -> None:
    def script(text: str) -> list[tuple[float, str]] | None:
        if text == "forward 100":
            return [(0.35, "ok")]  # arrives after the client gave up at 0.2 s
        if text == "back 20":
            return [(0.05, "error Not joystick")]
        if text == "battery?":
            return [(0.05, "73")]
        return [(0.0, "ok")]

    drone, client = drone_factory(script)
    with pytest.raises(TelloTimeoutError):
        client.command("forward 100", 0.2)
    # The move's late "ok" must not be taken as this command's answer (a FIFO client would).
    with pytest.raises(TelloError) as e:
        client.command("back 20", 2.0)
    assert e.value.reply == "Not joystick"
    assert client.stray_replies == 1
    assert client.query("battery?") == "73"
    # The timed-out move was sent exactly once: never re-flown.
    assert [t for _, t in drone.received].count("forward 100") == 1


def test_unsolicited_and_wrong_shape_replies_are_discarded(
    drone_factory: Factory,
) -> None:
    def script(text: str) -> list[tuple[float, str]] | None:
        if text == "battery?":
            # An "ok" (someone else's) then the value: only the value answers a query.
            return [(0.0, "ok"), (0.05, "64")]
        return [(0.0, "ok")]

    drone, client = drone_factory(script)
    assert client.command("command", 1.0) == "ok"
    drone.unsolicited("ok", ("127.0.0.1", client.local_port))
    time.sleep(0.05)  # let the stray land before the next command; no condition to poll on the wire
    assert client.query("battery?") == "64"
    assert client.stray_replies >= 2


def test_rc_and_emergency_do_not_wait(
    drone_factory: Factory,
) -> None:
    def script(text: str) -> list[tuple[float, str]] | None:
        if text.startswith("forward"):
            return None  # a move that never answers
        return [] if text.startswith("rc") else [(0.0, "ok")]

    drone, client = drone_factory(script)
    from edge.tello import SupersededError

    outcome: list[BaseException] = []

    def move() -> None:
        try:
            client.command("forward 500", 1.5)
        except BaseException as e:
            outcome.append(e)

    t = threading.Thread(target=move)
    t.start()
    deadline = time.monotonic() + 5.0  # generous for a loaded machine: the loop ends on the condition
    while not drone.received and time.monotonic() < deadline:
        time.sleep(0.005)
    t0 = time.monotonic()
    assert client.rc(10, -20, 30, -40) == "rc 10 -20 30 -40"
    client.emergency()
    assert time.monotonic() - t0 < 0.05
    deadline = time.monotonic() + 5.0  # generous for a loaded machine: the loop ends on the condition
    while len(drone.received) < 3 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert [r for _, r in drone.received][:3] == ["forward 500", "rc 10 -20 30 -40", "emergency"]
    with pytest.raises(ValueError):
        client.rc(0, 101, 0, 0)
    t.join()
    # The emergency ended the move: its "ok" did not pass for the move's.
    assert outcome and isinstance(outcome[0], SupersededError)


def test_urgent_land_takes_over_a_move_in_flight(
    drone_factory: Factory,
) -> None:
    from edge.tello import SupersededError

    def script(text: str) -> list[tuple[float, str]] | None:
        return None if text.startswith("forward") else [(0.05, "ok")]

    _, client = drone_factory(script)
    errors: list[BaseException] = []

    def move() -> None:
        try:
            client.command("forward 500", 3.0)
        except BaseException as e:
            errors.append(e)

    t = threading.Thread(target=move)
    t.start()
    deadline = time.monotonic() + 5.0  # generous for a loaded machine: the loop ends on the condition
    while not client.busy and time.monotonic() < deadline:
        time.sleep(0.005)
    assert client.command("land", 1.0, urgent=True) == "ok"
    t.join(3)
    assert errors and isinstance(errors[0], SupersededError)


def test_state_datagram_parses_into_shared_state() -> None:
    f = parse_state_fields(SAMPLE)
    assert f["mpry"] == "0,0,0" and f["agz"] == "-988.00"
    st = parse_state(SAMPLE, flying=False)
    assert st.battery_pct == 87 and st.height_cm == 0 and st.tof_cm == 10
    assert st.roll_deg == 5 and st.yaw_deg == -12
    # dm/s -> cm/s; Tello y right / z down -> body y left / z up.
    assert st.vel_cm_s == [30.0, 20.0, -10.0]
    assert st.extra is not None
    assert st.extra["templ"] == 44 and st.extra["temph"] == 47 and st.extra["baro"] == pytest.approx(17.84)
    assert st.extra["agz"] == -988.0 and "mpry" not in st.extra
    # SDK 1.3 (no mission pad fields) parses too.
    st13 = parse_state(SAMPLE.split(b"mpry:0,0,0;")[1], flying=True)
    assert st13.flying and st13.battery_pct == 87


def test_import_edge_stays_light() -> None:
    import subprocess
    import sys

    code = (
        "import sys, edge, edge.relay, edge.__main__; "
        "bad = [m for m in ('torch', 'pybullet', 'sim', 'gcs') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
