"""Round-trip time through mavnav's own transport layer against a raw UDP socket, side by side.

Each round trip: this process sends a payload, an echo process (a real second process) sends it
back. Zenoh uses ``shared.transport`` sessions (peer mode, explicit loopback endpoint, scouting
off); the baseline is a pair of plain UDP sockets. Payload sizes 64 B and 50 KB (a 320x240 JPEG).
Target: median overhead over raw UDP <= 0.3 ms at 50 KB.

    .venv/bin/python bench/transport.py [--rounds 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.transport import ZenohOptions, free_port, open_session, wait_for_peers, wait_matching

PING = "bench/transport/ping"
PONG = "bench/transport/pong"
SIZES = (64, 50 * 1024)


def echo_zenoh(endpoint: str) -> None:
    import zenoh

    with open_session(ZenohOptions(connect=[endpoint], multicast=False)) as s:
        wait_for_peers(s, 10)
        pub = s.declare_publisher(PONG, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        s.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        print("ready", flush=True)
        sys.stdin.read()  # run until the parent closes our stdin


def echo_udp(port: int) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("127.0.0.1", port))
    print("ready", flush=True)
    while True:
        data, addr = sock.recvfrom(65535)
        if data == b"quit":
            return
        sock.sendto(data, addr)


def spawn(role: str, arg: str) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, __file__, "--role", role, "--arg", arg],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout is not None
    line = p.stdout.readline()
    if line.strip() != "ready":
        raise RuntimeError(f"echo process {role} failed to start")
    return p


def bench_udp(rounds: int) -> dict[int, np.ndarray]:
    port = free_port(socket.SOCK_DGRAM)
    p = spawn("udp", str(port))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.settimeout(2.0)
    out = {}
    try:
        for size in SIZES:
            payload = os.urandom(size)
            times = np.empty(rounds)
            for i in range(rounds + 50):
                t0 = time.perf_counter_ns()
                sock.sendto(payload, ("127.0.0.1", port))
                sock.recvfrom(65535)
                if i >= 50:  # warm-up
                    times[i - 50] = (time.perf_counter_ns() - t0) / 1e3
            out[size] = times
    finally:
        sock.sendto(b"quit", ("127.0.0.1", port))
        p.wait(5)
    return out


def bench_zenoh(rounds: int) -> dict[int, np.ndarray]:
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    out = {}
    with open_session(ZenohOptions(listen=[endpoint], multicast=False)) as s:
        p = spawn("zenoh", endpoint)
        try:
            sub = s.declare_subscriber(PONG, zenoh.handlers.FifoChannel(16))
            pub = s.declare_publisher(PING, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            if not wait_matching(pub, 10):
                raise RuntimeError("echo process never subscribed")
            for size in SIZES:
                payload = os.urandom(size)
                times = np.empty(rounds)
                for i in range(rounds + 50):
                    t0 = time.perf_counter_ns()
                    pub.put(payload)
                    sub.recv()
                    if i >= 50:
                        times[i - 50] = (time.perf_counter_ns() - t0) / 1e3
                out[size] = times
        finally:
            assert p.stdin is not None
            p.stdin.close()
            p.wait(10)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--role", choices=["zenoh", "udp"], help=argparse.SUPPRESS)
    ap.add_argument("--arg", help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, help="also write the figures as JSON here")
    args = ap.parse_args()
    if args.role == "zenoh":
        echo_zenoh(args.arg)
        return 0
    if args.role == "udp":
        echo_udp(int(args.arg))
        return 0

    udp = bench_udp(args.rounds)
    zen = bench_zenoh(args.rounds)
    rows = []
    print(f"round trips: {args.rounds} per size, loopback, load average {os.getloadavg()[0]:.2f}")
    print(
        f"{'payload':>8} | {'raw UDP p50':>11} {'p99':>8} | {'zenoh p50':>10} {'p99':>8} | "
        f"{'overhead p50':>12} {'ratio':>6}"
    )
    for size in SIZES:
        u50, u99 = np.percentile(udp[size], [50, 99])
        z50, z99 = np.percentile(zen[size], [50, 99])
        rows.append(
            {
                "bytes": size,
                "udp_p50_us": u50,
                "udp_p99_us": u99,
                "zenoh_p50_us": z50,
                "zenoh_p99_us": z99,
                "overhead_p50_ms": (z50 - u50) / 1e3,
                "ratio_p50": z50 / u50,
            }
        )
        print(
            f"{size:>8} | {u50:>9.0f}us {u99:>6.0f}us | {z50:>8.0f}us {z99:>6.0f}us | "
            f"{(z50 - u50) / 1e3:>10.3f}ms {z50 / u50:>6.2f}"
        )
    big = rows[-1]
    verdict = "meets" if big["overhead_p50_ms"] <= 0.3 else "MISSES"
    print(f"50 KB median overhead {big['overhead_p50_ms']:.3f} ms: {verdict} the <= 0.3 ms target")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
