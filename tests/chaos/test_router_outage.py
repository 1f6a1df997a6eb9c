"""Router down 3 s, through a router (client mode, as in the secure profile): the programs
reconnect fast, the edge only hovers, and the pilot resumes without a restart. Down 7.5 s: the edge
lands by its rule (5 s), and the pilot, whether the link returns during the descent or after it,
names the edge's landing (``State.landing_cause`` ``pilot_lost``, typed in its ``not_flying``
hold) and says it waits for a take-off, in one log line, instead of waiting silently or flying."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from bench.chaos import Procs, end_pilot, router_outage, start_rig
from shared.transport import wait_until

log = logging.getLogger(__name__)

WHILE_DOWN = "while the link was down (its own rule: pilot_lost): waiting for take-off"


def test_router_outages_resume_the_flight_or_say_what_the_pilot_waits_for(tmp_path: Path) -> None:
    rig = start_rig(Procs(tmp_path), "router")
    try:
        pilot = rig.fly_until_moving()
        row = router_outage(rig, pilot, down_s=3.0)
        log.info("router down 3 s: %s", row)
        # The bound is 1.5 s (clients reconnect, a heartbeat goes through, the edge ticks at 20 Hz);
        # asserted with margin for a loaded 2-core machine. bench/chaos.py reports the figures.
        assert row["reconnect_s"] is not None and row["reconnect_s"] <= 2.5, row
        assert not row["edge_landed"] and row["still_flying"], row
        assert row["pilot_resumed"] and row["moved_after"] and row["pilot_alive"], row
        # Longer than the edge's 5 s landing rule: the vehicle lands; the pilot says so and waits.
        assert rig.router is not None
        rig.router.kill()
        # The rule lands at 5 s and the descent takes about 2 s, so the link returns during it or
        # just after (2.5 s of margin for a late rule on a loaded machine): either way the pilot
        # must name the edge's landing. (Before State carried landing_cause, a pilot back during
        # the descent saw flying=True, then called the landing "not by this pilot":
        # docs/results.md, sessions 11 and 12.)
        time.sleep(7.5)
        rig.router.start()
        assert wait_until(lambda: WHILE_DOWN in Procs.output(pilot), 15.0), Procs.output(pilot)[-3000:]
        assert wait_until(lambda: not rig.watch.flying(), 10.0) and pilot.poll() is None
        assert end_pilot(pilot) == 0, Procs.output(pilot)[-3000:]
        summary = json.loads((rig.out / "pilot" / "flight_summary.json").read_text())
        holds = [h for h in summary["holds"] if h["reason"] == "not_flying"]
        assert holds and holds[0]["cause"] == "pilot_lost", summary["holds"]
        assert WHILE_DOWN in holds[0]["text"], summary["holds"]
        log.info("the pilot's landing hold: %s", holds[0]["text"])
        assert "Traceback" not in Procs.output(pilot)
    finally:
        rig.close()
