"""The operator station's figures, measured on real processes on loopback.

1. ``gcs console`` with one page open in Debian's headless Chromium while ``gcs fly`` flies the
   simulator (camera 320x240 at 15 fps): the camera's latency from the frame's stamp (the
   simulator's render time) to the image shown in the page, measured in the page; the console
   process's CPU (% of one core, from /proc, the browser's own not counted), beside the same
   console with no page open.
2. Operator command -> the vehicle's ``accepted`` answer (``stop``, repeated), and ``land`` ->
   ``completed``, on the simulator path (``python -m sim``) and the SITL path
   (``python -m sim --tello`` -> ``python -m edge``), from a client that publishes on
   ``cmd/operator`` and matches the answer by session and seq (what ``gcs op`` does).

    .venv/bin/python bench/console.py [--seconds 20] [--commands 30] [--no-sitl]

Targets: page latency p50 <= 100 ms; console <= 10 % of one core;
command -> accepted p50 <= 50 ms. Prints what it measured, with the machine's load.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.operator import OperatorLink
from shared.keys import Keyspace
from shared.messages import (
    LandCmd,
    StopCmd,
    TakeoffCmd,
)
from shared.transport import (
    Presence,
    ZenohOptions,
    free_port,
    open_session,
    wait_matching,
    wait_until,
)

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen([PY, *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        p.log_path = self.tmp / f"{name}.log"  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    @staticmethod
    def output(p: subprocess.Popen[bytes]) -> str:
        return Path(p.log_path).read_text(errors="replace")  # type: ignore[attr-defined]

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (from /proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_percent(pid: int, seconds: float) -> float:
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return 100.0 * (cpu_s(pid) - c0) / (time.monotonic() - t0)


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q / 100.0 * len(s)))]


def command_latency(procs: Procs, path: str, n: int) -> dict[str, Any]:
    """``stop`` -> accepted (n times, in flight) and ``land`` -> completed, on one path."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    vid = f"bench{path}"
    keys = Keyspace(vehicle=vid)
    z = ["--no-multicast", "--connect", ep, "--vehicle", vid]
    with open_session(ZenohOptions(listen=[ep], multicast=False)) as s:
        alive = Presence(s, keys.alive_any())
        state_seen = threading.Event()
        s.declare_subscriber(keys.state(), lambda _x: state_seen.set())
        ans = OperatorLink(s, keys)
        if path == "sim":
            procs.start(f"sim-{path}", "-m", "sim", "--arena", "testbed", "--density", "low",
                        "--camera-size", "64x48", "--rate", "2", *z)  # fmt: skip
            role = "sim"
        else:
            cmd_p, st_p, vid_p = (
                free_port(socket.SOCK_DGRAM),
                free_port(socket.SOCK_DGRAM),
                free_port(socket.SOCK_DGRAM),
            )
            ports = [
                "--tello-cmd-port",
                str(cmd_p),
                "--tello-state-port",
                str(st_p),
                "--tello-video-port",
                str(vid_p),
            ]
            procs.start(
                "emulator", "-m", "sim", "--tello", "--tello-bind", "127.0.0.1", *ports, "--no-multicast"
            )
            procs.start("edge", "-m", "edge", "--tello-ip", "127.0.0.1", "--bind-ip", "127.0.0.1", *ports, *z)
            role = "edge"
        if not alive.wait_for(lambda a: keys.alive(role) in a, 60) or not wait_matching(ans.pub, 30):  # type: ignore[arg-type]
            raise SystemExit(f"{path}: the vehicle did not come up")
        state_seen.wait(30)
        time.sleep(3.0 if path == "sitl" else 0.5)  # the edge's SDK mode and video (pre-flight)
        up, _ = ans.send_and_wait(TakeoffCmd(ttl_ms=3000), "completed", 30.0)
        if up is None or up.code != "completed":
            raise SystemExit(f"{path}: take-off not completed")
        accepted = []
        for i in range(n):
            ev, dt = ans.send_and_wait(StopCmd(ttl_ms=3000), "accepted", 20.0)
            if ev is not None and ev.code == "accepted":
                accepted.append(dt * 1000.0)
            print(f"\r  {path}: stop {i + 1}/{n}", end="", flush=True)
            time.sleep(0.1)
        print()
        down, land_dt = ans.send_and_wait(LandCmd(ttl_ms=3000), "completed", 30.0)
        land = land_dt if down is not None and down.code == "completed" else None
        ans.close()
        alive.close()
    procs.stop_all()
    procs.procs.clear()
    return {
        "path": path,
        "n": len(accepted),
        "p50": statistics.median(accepted) if accepted else float("nan"),
        "p95": pct(accepted, 95) if accepted else float("nan"),
        "land_s": land if land is not None else float("nan"),
    }


def console_figures(procs: Procs, seconds: float) -> dict[str, Any]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    ep = f"tcp/127.0.0.1:{free_port()}"
    vid = "benchconsole"
    keys = Keyspace(vehicle=vid)
    z = ["--no-multicast", "--connect", ep, "--vehicle", vid]
    with open_session(ZenohOptions(listen=[ep], multicast=False)) as s:
        alive = Presence(s, keys.alive_any())
        published = [0]
        s.declare_subscriber(keys.camera(), lambda _x: published.__setitem__(0, published[0] + 1))
        procs.start("sim", "-m", "sim", "--arena", "hallway", "--publish-depth", *z)
        if not alive.wait_for(lambda a: keys.alive("sim") in a, 60):
            raise SystemExit("the simulator did not come up")
        pilot = procs.start("pilot", "-m", "gcs", "fly", "--takeoff", "--depth", "sim-truth", *z)
        port = free_port()
        console = procs.start("console", "-m", "gcs", "console", "--port", str(port), *z)
        if not wait_until(lambda: "console for" in Procs.output(console), 30):
            raise SystemExit(Procs.output(console))
        m = re.search(r"(http://127\.0\.0\.1:\d+/\?token=\S+)", Procs.output(console))
        assert m is not None
        if not wait_until(lambda: "flying" in Procs.output(pilot), 90):
            raise SystemExit(Procs.output(pilot)[-2000:])
        print(f"  console with no page: {seconds:.0f} s ...", flush=True)
        idle = cpu_percent(console.pid, seconds)
        opts = webdriver.ChromeOptions()
        opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
        for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
            opts.add_argument(a)
        d = webdriver.Chrome(
            service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"), options=opts
        )
        try:
            d.get(m.group(1))
            wait_until(lambda: d.execute_script("return window.mavnav.frames") > 10, 30)
            d.execute_script("window.mavnav.latencies.length = 0;")
            f0 = d.execute_script("return window.mavnav.frames")
            p0 = published[0]
            print(f"  console with one page: {seconds:.0f} s ...", flush=True)
            t0 = time.monotonic()
            busy = cpu_percent(console.pid, seconds)
            fps = (d.execute_script("return window.mavnav.frames") - f0) / (time.monotonic() - t0)
            sim_fps = (published[0] - p0) / (time.monotonic() - t0)
            lat = list(d.execute_script("return window.mavnav.latencies"))
        finally:
            d.quit()
        alive.close()
    procs.stop_all()
    procs.procs.clear()
    return {
        "idle_cpu": idle,
        "page_cpu": busy,
        "fps": fps,
        "sim_fps": sim_fps,
        "n": len(lat),
        "p50": statistics.median(lat),
        "p95": pct(lat, 95),
    }


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="each CPU window (default 20)")
    ap.add_argument("--commands", type=int, default=30, help="stop commands per path (default 30)")
    ap.add_argument("--no-sitl", action="store_true", help="skip the SITL (emulator + edge) path")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        procs = Procs(Path(tmp))
        try:
            load0 = os.getloadavg()[0]
            c = console_figures(procs, args.seconds)
            rows = [command_latency(procs, "sim", args.commands)]
            if not args.no_sitl:
                rows.append(command_latency(procs, "sitl", args.commands))
            load1 = os.getloadavg()[0]
        finally:
            procs.stop_all()
    print(f"\nmachine: {os.cpu_count()} cores, load average {load0:.1f} at start, {load1:.1f} at end")
    print("\n| console (sim 320x240 @ 15 fps, gcs fly, one headless Chromium page) | measured | target |")
    print("|---|---|---|")
    print(f"| camera frames published by the simulator (seen by this bench) | {c['sim_fps']:.1f} fps | 15 |")
    print(f"| camera frames shown in the page | {c['fps']:.1f} fps | all published |")
    lat = f"{c['p50']:.0f} / {c['p95']:.0f} ms"
    print(f"| camera stamp -> shown in the page, p50 / p95 ({c['n']} frames) | {lat} | p50 <= 100 ms |")
    print(f"| console CPU, one page open | {c['page_cpu']:.1f} % of one core | <= 10 % |")
    print(f"| console CPU, no page | {c['idle_cpu']:.1f} % of one core | - |")
    print("\n| operator command (loopback) | stop -> accepted p50 / p95 | n | land -> completed | target |")
    print("|---|---|---|---|---|")
    for r in rows:
        acc = f"{r['p50']:.1f} / {r['p95']:.1f} ms"
        print(f"| {r['path']} | {acc} | {r['n']} | {r['land_s']:.2f} s | p50 <= 50 ms |")


if __name__ == "__main__":
    main()
