"""``python -m gcs op``: one operator command through a real simulator process, answered by the
vehicle's typed events (exit codes: 0 accepted/done, 1 refused, 2 usage, 3 no answer)."""

from __future__ import annotations

import signal
import time

import zenoh

from shared.keys import Keyspace
from shared.messages import Event, State, decode
from shared.transport import Presence, wait_until
from tests.conftest import Procs, zenoh_flags


def test_op_commands_answered_by_the_simulator(hub: zenoh.Session, zenoh_endpoint: str, procs: Procs) -> None:
    keys = Keyspace(vehicle="optest")
    states: list[State] = []
    events: list[Event] = []
    subs = [
        hub.declare_subscriber(keys.state(), lambda s: states.append(decode(s.payload.to_bytes(), State))),
        hub.declare_subscriber(
            keys.event_any(), lambda s: events.append(decode(s.payload.to_bytes(), Event))
        ),
    ]
    alive = Presence(hub, keys.alive_any())
    z = [*zenoh_flags(zenoh_endpoint, listen=False), "--vehicle", keys.vehicle]
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "64x48", "--rate", "2", *z,
        name="sim",
    )  # fmt: skip
    try:
        assert alive.wait_for(lambda a: keys.alive("sim") in a, 30), Procs.output(sim)

        def op(*argv: str) -> tuple[int, str]:
            p = procs.start("-m", "gcs", "op", *argv, *z, name="op")
            rc = Procs.wait_exit(p, 60)
            return rc, Procs.output(p)

        # On the ground a landing is refused by the vehicle, with its cause.
        rc, out = op("land")
        assert rc == 1 and "not_flying" in out, out
        rc, out = op("takeoff", "--wait", "done", "--timeout", "20")
        assert rc == 0 and "completed" in out, out
        assert wait_until(lambda: bool(states) and states[-1].flying, 5)
        assert any(e.code == "operator_latched" for e in events)
        rc, out = op("stop")
        assert rc == 0 and "accepted" in out, out
        rc, out = op("release", "--wait", "done")
        assert rc == 0, out
        assert wait_until(lambda: any(e.code == "operator_released" for e in events), 5)
        # Emergency needs a confirmation, then cuts the motors.
        rc, out = op("emergency")
        assert rc == 2 and "--yes" in out, out
        rc, out = op("emergency", "--yes", "--wait", "done")
        assert rc == 0, out
        assert wait_until(lambda: not states[-1].flying, 10)
        # Nobody there: exit 3, fast.
        t0 = time.monotonic()
        away = [*zenoh_flags(zenoh_endpoint, listen=False), "--vehicle", "nobody"]
        p = procs.start("-m", "gcs", "op", "stop", "--timeout", "1", *away, name="op")
        assert Procs.wait_exit(p, 30) == 3, Procs.output(p)
        assert "no vehicle" in Procs.output(p) and time.monotonic() - t0 < 20
        # Ctrl-C while it waits: a clear line and exit 130, no traceback.
        p = procs.start("-m", "gcs", "op", "stop", "--timeout", "60", *away, name="op")
        assert wait_until(lambda: "unsecured" in Procs.output(p), 30), Procs.output(p)
        p.send_signal(signal.SIGINT)
        assert Procs.wait_exit(p, 30) == 130, Procs.output(p)
        assert "interrupted" in Procs.output(p) and "Traceback" not in Procs.output(p)
        assert sim.poll() is None, Procs.output(sim)
    finally:
        for s in subs:
            s.undeclare()
        alive.close()
