"""Edge video benchmark: latency from the last UDP datagram of a frame to its JPEG on Zenoh, and the
edge process's CPU use, at the Tello's 960x720 and 30 fps.

A bench-side "drone" answers the SDK commands, sends state at 10 Hz and streams real H.264
(libx264 with the Tello-like settings, encoded up front from simulator renders so the encoder's
CPU is not counted) in <= 1460-byte datagrams, recording when each frame's last datagram left.
The edge under test is the real ``python -m edge`` process; a Zenoh subscriber in this process
matches each JPEG to its frame by the header's ``seq`` (the edge's access-unit counter).

    .venv/bin/python bench/edge.py [--seconds 20] [--fps 30] [--jpeg-quality 85]

Targets on the 2-core dev machine: p50 <= 15 ms, CPU <= 35 % of one core. The machine is shared:
the load average is printed beside the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared.keys import Keyspace  # noqa: E402
from shared.transport import ZenohOptions, attachment_json, free_port, open_session, wait_until  # noqa: E402
from sim.tello import H264Stream, split_access_unit  # noqa: E402


def render_frames(n: int, size: tuple[int, int]) -> list[np.ndarray]:
    """Simulator renders along a straight flight down the hallway (upscaled to 960x720 later)."""
    from sim.arenas import StartSampler, build_arena
    from sim.world import World

    spec = build_arena("hallway", seed=0)
    world = World(spec)
    pose = StartSampler(spec).fixed(0, 0)
    out = []
    import math

    for i in range(n):
        d = 0.02 * i
        yaw = pose.yaw_deg + 10 * math.sin(i / 20)
        psi = math.radians(-pose.yaw_deg)
        pos = (pose.x + d * math.cos(psi), pose.y + d * math.sin(psi), 1.0)
        rgb, _ = world.render_rgbd(pos, yaw, *size)
        out.append(np.ascontiguousarray(rgb))
    world.close()
    return out


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window (s)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--jpeg-quality", type=int, default=85)
    ap.add_argument(
        "--unique-frames", type=int, default=150, help="distinct renders, looped (multiple of 30)"
    )
    ap.add_argument(
        "--render-size",
        default="320x240",
        help="render size before the upscale to 960x720 (960x720: full detail, ~0.5 s per render)",
    )
    args = ap.parse_args()

    print(f"encoding {args.unique_frames} frames at 960x720 ...", flush=True)
    enc = H264Stream((960, 720), args.fps)
    aus: list[bytes] = []
    rw, _, rh = args.render_size.partition("x")
    for img in render_frames(args.unique_frames, (int(rw), int(rh))):
        aus += enc.encode(img)
    sizes = np.array([len(a) for a in aus])

    cmd_port, state_port, video_port = (free_port(socket.SOCK_DGRAM) for _ in range(3))
    zport = free_port(socket.SOCK_STREAM)
    ep = f"tcp/127.0.0.1:{zport}"
    drone = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    drone.bind(("127.0.0.1", cmd_port))
    drone.settimeout(0.1)
    stop = threading.Event()
    client: list[tuple[str, int]] = []

    def answer() -> None:
        while not stop.is_set():
            try:
                data, addr = drone.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            if not client:
                client.append(addr)
            text = data.decode()
            if not text.startswith("rc"):
                drone.sendto(b"100" if text.endswith("?") else b"ok", addr)

    def state() -> None:
        line = (
            b"mid:-1;x:0;y:0;z:0;mpry:0,0,0;pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;templ:40;temph:43;"
            b"tof:10;h:0;bat:90;baro:100.00;time:0;agx:0.00;agy:0.00;agz:-1000.00;\r\n"
        )
        while not stop.wait(0.1):
            drone.sendto(line, ("127.0.0.1", state_port))

    threading.Thread(target=answer, daemon=True).start()
    threading.Thread(target=state, daemon=True).start()

    session = open_session(ZenohOptions(listen=[ep], multicast=False))
    keys = Keyspace(vehicle="bench")
    sent_ns: dict[int, int] = {}
    got: list[tuple[int, int, int]] = []  # (seq, recv_ns, edge stamp_ns)

    def on_frame(sample: object) -> None:
        t = time.time_ns()
        head = attachment_json(sample)  # type: ignore[arg-type]
        if head:
            got.append((int(head["seq"]), t, int(head["stamp_ns"])))

    sub = session.declare_subscriber(keys.camera(), on_frame)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    edge = subprocess.Popen(
        [sys.executable, "-m", "edge", "--tello-ip", "127.0.0.1", "--tello-cmd-port", str(cmd_port),
         "--tello-state-port", str(state_port), "--tello-video-port", str(video_port),
         "--bind-ip", "127.0.0.1", "--vehicle", "bench", "--jpeg-quality", str(args.jpeg_quality),
         "--no-multicast", "--connect", ep],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        if not wait_until(lambda: bool(client), 30.0):
            print("edge never connected")
            return 1
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        dest = ("127.0.0.1", video_port)
        period = 1.0 / args.fps
        warm = int(2 * args.fps)
        total = warm + int(args.seconds * args.fps)
        t_next = time.perf_counter()
        cpu0 = wall0 = 0.0
        for i in range(total):
            if i == warm:
                cpu0, wall0 = cpu_seconds(edge.pid), time.monotonic()
            for part in split_access_unit(aus[i % len(aus)]):
                tx.sendto(part, dest)
            sent_ns[i + 1] = time.time_ns()
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
        cpu1, wall1 = cpu_seconds(edge.pid), time.monotonic()
        wait_until(lambda: bool(got) and got[-1][0] >= total - 2, 2.0)
    finally:
        stop.set()
        edge.terminate()
        edge.wait(10)
        sub.undeclare()
        session.close()
        drone.close()

    lat = np.array([(r - sent_ns[s]) / 1e6 for s, r, _ in got if s in sent_ns and s > warm])
    inside = np.array([(r - st) / 1e6 for s, r, st in got if s > warm])
    measured = total - warm
    cpu_pct = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
    load = os.getloadavg()
    rows = [
        ("frames sent / JPEGs received", f"{measured} / {len(lat)} ({100 * len(lat) / measured:.0f} %)"),
        ("H.264 frame size (bytes), mean / max", f"{sizes.mean():.0f} / {sizes.max()}"),
        ("latency last datagram -> JPEG on Zenoh, p50", f"{np.percentile(lat, 50):.1f} ms"),
        (
            "  p90 / p99 / max",
            f"{np.percentile(lat, 90):.1f} / {np.percentile(lat, 99):.1f} / {lat.max():.1f} ms",
        ),
        ("  inside the edge (its arrival stamp -> receipt), p50", f"{np.percentile(inside, 50):.1f} ms"),
        ("edge CPU (one core = 100 %)", f"{cpu_pct:.0f} %"),
        ("load average 1/5/15 min (shared machine)", f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}"),
        ("cores", f"{os.cpu_count()}"),
    ]
    print(
        f"\nedge video at 960x720 (from {args.render_size} renders), {args.fps:.0f} fps, "
        f"JPEG quality {args.jpeg_quality}, {args.seconds:.0f} s"
    )
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    print(json.dumps({"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                      "cpu_pct": cpu_pct, "load1": load[0]}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
