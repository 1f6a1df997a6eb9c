"""Loss and jitter on the Tello command link (a UDP proxy between the edge and the emulator): no
move is ever flown twice. A move whose command was lost is not flown and not re-sent; a move whose
``ok`` was lost was flown once and is not re-sent either (the pilot hears ``interrupted``/
``timeout`` and decides); the late replies of a jittery link never answer the next command."""

from __future__ import annotations

import functools
from typing import Any

import pytest

from shared.messages import Command, MoveCmd
from shared.transport import wait_until
from tests.edge.conftest import Rig, TestPilot
from tests.edge.udp_proxy import LossyProxy

LOST_COMMAND, LOST_REPLY = "cw 22", "cw 24"


def _drop(direction: str, text: str, last_up: str) -> bool:
    if direction == "up":
        return text == LOST_COMMAND
    return last_up == LOST_REPLY and text == "ok"


def _answered(p: TestPilot, m: Command) -> bool:
    return any(p.answer(m, c) is not None for c in ("completed", "interrupted", "refused"))


@pytest.mark.timeout(90)
def test_no_move_is_flown_twice_over_a_lossy_jittery_link(rig_factory: Any) -> None:
    proxies: list[LossyProxy] = []

    def through_proxy(emu_port: int) -> int:
        # 20 % of rc datagrams (keep-alives, hovers) lost at random; every datagram delayed 0-40 ms.
        px = LossyProxy(
            ("127.0.0.1", emu_port),
            loss=0.2,
            jitter_s=0.04,
            seed=7,
            drop=_drop,
            lossy=lambda t: t.startswith("rc"),
        )
        proxies.append(px)
        return px.port

    rig: Rig = rig_factory(cmd_link=through_proxy)
    px = proxies[0]
    try:
        p = rig.pilot
        p.alive()
        p.heartbeat()
        rig.fly()
        yaw0 = rig.vehicle.yaw_deg
        answers: dict[int, str] = {}
        flown = 0
        for deg in range(21, 27):
            move = p.send(MoveCmd(op="cw", deg=deg))
            assert wait_until(functools.partial(_answered, p, move), 12.0), f"no answer to cw {deg}"
            answers[deg] = next(c for c in ("completed", "interrupted", "refused") if p.answer(move, c))
            if f"cw {deg}" != LOST_COMMAND:
                flown += deg
        # Each move left the edge once, whatever became of it, and reached the drone at most once.
        for deg in range(21, 27):
            assert px.sent_up(f"cw {deg}") == 1, (deg, px.sent_up(f"cw {deg}"))
            assert px.delivered_up(f"cw {deg}") == (0 if f"cw {deg}" == LOST_COMMAND else 1)
        assert answers[22] == "interrupted" and answers[24] == "interrupted"
        assert all(answers[d] == "completed" for d in (21, 23, 25, 26)), answers
        # The drone turned by the moves it received, each once (cw is positive yaw here).
        assert wait_until(lambda: abs((rig.vehicle.yaw_deg - yaw0) % 360 - flown) < 3.0, 3.0), (
            rig.vehicle.yaw_deg - yaw0,
            flown,
        )
        lost_rc = sum(1 for c in px.crossings if c.text.startswith("rc") and not c.delivered)
        assert rig.vehicle.flying and rig.edge.client.timeouts == 2, (lost_rc, rig.edge.client.timeouts)
    finally:
        for x in proxies:
            x.close()
