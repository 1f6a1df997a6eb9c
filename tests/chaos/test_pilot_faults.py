"""Peer to peer, the real programs on loopback (bench/chaos.py's rig, one trial each here):

- pilot kill -9 and kill -STOP: the hover command (``rc 0 0 0 0``) and ``land`` reach the Tello
  emulator on time, seen by a UDP proxy between the edge and the emulator, and a healthy
  subscriber keeps its camera and state, also while a recorder is frozen (SIGSTOP) behind full
  socket buffers;
- poison on every subscribed key, three floods: no process exits, no traceback, bounded memory;
- a garbage-command flood from a foreign peer: no valid pilot command goes unanswered.

The issue's bounds are hover <= 1.2 s, land <= 5.5 s, rates >= 90 %, RSS <= baseline + 150 MB
(bench/chaos.py runs >= 10 trials and reports them); asserted here with margin for a loaded 2-core
CI machine. The figures are logged (``-o log_cli=true`` shows them)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import pytest

from bench.chaos import Procs, Rig, command_flood, pilot_fault, poison_floods, start_rig

log = logging.getLogger(__name__)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = start_rig(Procs(tmp_path_factory.mktemp("chaos")), "p2p")
    try:
        yield r
    finally:
        r.close()


def _check(row: dict[str, Any]) -> None:
    log.info("pilot fault: %s", row)
    assert row["hover_s"] is not None and 0.8 <= row["hover_s"] <= 1.6, row
    # The 5 s rule, not the Tello's own 15 s auto-land nor an early one.
    assert row["land_s"] is not None and 4.5 <= row["land_s"] <= 6.5, row
    # Rates swing with the CPU left on a loaded 2-core machine: a loose bound, the figures logged.
    assert row["camera_hz_after"] >= 0.4 * row["camera_hz_before"] > 0, row
    assert row["state_hz_after"] >= 0.4 * row["state_hz_before"] > 0, row


def test_pilot_kill9_with_a_frozen_recorder_then_sigstop(rig: Rig) -> None:
    _check(pilot_fault(rig, "kill9", frozen_recorder=True))
    _check(pilot_fault(rig, "stop", frozen_recorder=False))
    for p in rig.procs.procs[:2]:  # the edge and the emulator lived through it all
        assert p.poll() is None, Procs.output(p)[-3000:]


def test_poison_on_every_key_three_floods(rig: Rig) -> None:
    r = poison_floods(rig, floods=3, repeat=1)
    log.info("poison: %s", r)
    assert all(r["alive"].values()) and r["recorder_exit"] == 0, r
    assert not any(r["tracebacks"].values()), r["tracebacks"]
    for name, after in r["rss_after_floods_mb"].items():
        assert r["rss_peak_mb"][name] <= r["rss_base_mb"][name] + 200, (name, r)
        assert after[-1] - after[0] <= 60, (name, after)  # no growth flood after flood (margin)


def test_garbage_flood_loses_no_valid_command(rig: Rig) -> None:
    r = command_flood(rig, rate_hz=1000.0, seconds=4.0)
    log.info("garbage flood: %s", r)
    assert r["garbage_sent"] > 2000, r
    assert r["quiet"]["lost"] == 0 and r["flood"]["lost"] == 0, r
    # The bound is p99 <= 2x the quiet p99 (bench/chaos.py reports it); here a loose one.
    assert r["flood"]["p99_ms"] <= 1000, r
