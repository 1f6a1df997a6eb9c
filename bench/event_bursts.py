"""Bursts of events to a healthy subscriber on a loaded machine: express publisher against the one
``shared.transport.declare_event_sender`` declares (batched), side by side in one run.

Two real sessions on loopback (peer to peer, scouting off), one subscriber that keeps up. Each
round sends a burst of ``--burst`` events as fast as a thread can, then waits for them all; while
``--hogs`` busy-loop processes load the CPUs (CI runs tests on two cores with far more work than
that). Both publishers are DROP (a frozen subscriber must not stall a sender), so what a burst
can lose is what Zenoh's transmit queue cannot hold while its task waits for a CPU. Target: no
event lost with the declared sender.

    .venv/bin/python bench/event_bursts.py [--rounds 200] [--burst 20] [--hogs 6]
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.transport import (
    ZenohOptions,
    declare_control_publisher,
    declare_event_sender,
    free_port,
    open_session,
    wait_for_peers,
    wait_matching,
)

log = logging.getLogger("bench.event_bursts")
KEY = "bench/event_bursts"


def hog(stop_at: float) -> None:
    while time.monotonic() < stop_at:
        pass


def run(
    send: Callable[[bytes], object], got: list[int], lock: threading.Lock, rounds: int, burst: int
) -> tuple[int, int]:
    """(bursts that lost any event, events lost)."""
    lossy = lost = 0
    for r in range(rounds):
        with lock:
            got.clear()
        for i in range(burst):
            send(b'{"code":"info","text":"burst %d","seq":%d}' % (r, i))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            with lock:
                if len(got) >= burst:
                    break
            time.sleep(0.005)
        with lock:
            n = len(got)
        if n < burst:
            lossy += 1
            lost += burst - n
        if (r + 1) % 50 == 0:
            log.info("  %d/%d rounds", r + 1, rounds)
    return lossy, lost


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rounds", type=int, default=200, help="bursts per publisher (default 200)")
    ap.add_argument("--burst", type=int, default=20, help="events per burst (default 20)")
    ap.add_argument("--hogs", type=int, default=6, help="busy-loop processes while it runs (default 6)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("shared.transport").setLevel(logging.ERROR)

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(ZenohOptions(listen=[ep], multicast=False))
    b = open_session(ZenohOptions(connect=[ep], multicast=False))
    wait_for_peers(b, 5.0)
    got: list[int] = []
    lock = threading.Lock()

    def on(_s: zenoh.Sample) -> None:
        with lock:
            got.append(1)

    sub = b.declare_subscriber(KEY, on)
    hogs = [mp.Process(target=hog, args=(time.monotonic() + 600,), daemon=True) for _ in range(args.hogs)]
    for p in hogs:
        p.start()
    rows = []
    try:
        # The events' QoS before (the control publisher, express: each message its own batch),
        # then the product's sender (the same publisher, batched).
        pub = declare_control_publisher(a, KEY)
        wait_matching(pub, 5.0)
        log.info("express: %d bursts of %d with %d hogs", args.rounds, args.burst, args.hogs)
        rows.append(("express publisher", *run(pub.put, got, lock, args.rounds, args.burst)))
        pub.undeclare()
        sender = declare_event_sender(a, KEY, "bench events")
        wait_matching(sender._pub, 5.0)  # type: ignore[arg-type]
        log.info("declare_event_sender: %d bursts of %d", args.rounds, args.burst)
        rows.append(("declare_event_sender", *run(sender.send, got, lock, args.rounds, args.burst)))
        sender.close()
    finally:
        for p in hogs:
            p.terminate()
        sub.undeclare()
        b.close()
        a.close()
    total = args.rounds * args.burst
    print(f"\n| publisher | bursts that lost events | events lost (of {total}) |")
    print("|---|---|---|")
    for name, lossy, lost in rows:
        print(f"| {name} | {lossy}/{args.rounds} | {lost} |")
    return 0 if rows[-1][2] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
