"""The pilot's latency: frame received -> command published, and the policy forward alone.

Part 1, end to end: a real second process publishes 320x240 JPEG frames (the simulator's default
stream; with truth depth beside them for ``sim-truth``) at 15 and 30 fps over Zenoh (loopback,
explicit endpoint). This process runs the pilot's own pieces (``FrameSlot`` -> ``Pipeline``:
decode, depth, view, D-PPO policy -> ``rc`` command published on ``cmd``) deciding on every
newest frame as fast as it can: its capacity, with the pilot's thread settings (one torch
thread). Latency is from the frame's arrival in this process to the command's ``put``; frames
dropped are the ones a newer frame replaced before the pilot got to them (never queued).

Part 2: the policy network's forward pass alone, batch 1: fp32 vs bf16 autocast (logits in fp32),
contiguous vs channels_last.

Configurations (``--depth``): ``pilot`` is what ``gcs fly`` flies by default: the shipped policy
on the shipped metric student, with the reflex (``gcs.pilot.reflex``, its shipped settings) and
its memory, each decision reported flown as the step loop reports it. ``student`` is the
relative student with an untrained policy of the same compute (the rows before session 17), and
``sim-truth`` the simulator's depth sent beside the frame.

Targets on the 2-core CPU: ``student`` + policy p50 <= 20 ms, p99 <= 50 ms. When the
student's trained weights are not shipped, an untrained student of the same architecture is used
(same compute) and the table says so.

With a CUDA device (``--device``, default ``auto``) both parts also run with depth and policy
on it (the pilot's ``--device``); without one the CUDA rows are skipped and the output says so.
Depth Anything in the loop on 960x720 frames is measured by ``bench/gpu.py``.

    .venv/bin/python bench/pilot.py [--seconds 10] [--json out.json] [--device cuda:0]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from shared.keys import Keyspace
from shared.transport import free_port

KEYS = Keyspace(vehicle="benchpilot")
W, H = 320, 240


def synthetic_frame(i: int) -> tuple[bytes, np.ndarray]:
    """A hallway-like RGB frame (texture + perspective shading) and its metric depth (m)."""
    import cv2

    xx = np.mgrid[0:H, 0:W][1].astype(np.float32)
    cx = W / 2 + 20 * np.sin(i / 10)
    dist = np.clip(1.0 + 8.0 * (1.0 - np.abs(xx - cx) / (W / 2)) ** 2, 0.5, 9.0)
    rng = np.random.default_rng(i)
    small = rng.integers(0, 60, (H // 8, W // 8, 3), dtype=np.uint8)
    tex = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    base = (200 - 18 * dist)[..., None] + tex.astype(np.float32)
    rgb = np.clip(base, 0, 255).astype(np.uint8)
    from shared.camera import encode_jpeg

    return encode_jpeg(rgb), dist.astype(np.float16)


def _shm() -> bool:
    """Both sessions with Zenoh's shared-memory transport unless ``--no-zenoh-shm`` (the publisher
    child reads it from the environment)."""
    return os.environ.get("MAVNAV_BENCH_SHM") == "1"


def publisher(endpoint: str, fps: float, seconds: float, truth: bool) -> None:
    """The frame source (run in its own process): camera at ``fps`` (+ truth depth)."""
    import zenoh

    from shared.messages import CameraHeader, Sequencer, encode
    from shared.transport import ZenohOptions, open_session, wait_for_peers, wait_matching

    frames = [synthetic_frame(i) for i in range(30)]
    with open_session(ZenohOptions(connect=[endpoint], multicast=False, shared_memory=_shm())) as s:
        wait_for_peers(s, 10)
        cam = s.declare_publisher(
            KEYS.camera(), encoding=zenoh.Encoding.IMAGE_JPEG, congestion_control=zenoh.CongestionControl.DROP
        )
        dep = s.declare_publisher(
            KEYS.truth_depth(),
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        wait_matching(cam, 10)
        if truth:
            wait_matching(dep, 10)
        seq = Sequencer()
        period = 1.0 / fps
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < seconds:
            jpeg, depth = frames[n % len(frames)]
            head = seq.stamp(CameraHeader(width=W, height=H))
            if truth:
                meta = {"v": 1, "seq": head.seq, "width": W, "height": H, "dtype": "float16", "unit": "m"}
                dep.put(depth.tobytes(), attachment=json.dumps(meta))
            cam.put(jpeg, attachment=encode(head))
            n += 1
            time.sleep(max(0.0, t0 + n * period - time.monotonic()))
        print(f"published {n}", flush=True)


def make_depth(name: str, tmp: Path, device: str = "cpu") -> tuple[Any, str]:
    from gcs.depth import DepthModelError, make_backend

    if name != "student":
        return make_backend(name), ""
    try:
        return make_backend("student", threads=1, device=device), ""
    except DepthModelError:
        from gcs.depth.student import StudentMeta, StudentNet, save_student

        path = tmp / "student_untrained.safetensors"
        save_student(path, StudentNet(), StudentMeta())
        return make_backend("student", path, threads=1, device=device), "untrained weights (same compute)"


def run_pipeline(
    depth_name: str, fps: float, seconds: float, tmp: Path, device: str = "cpu"
) -> dict[str, Any]:
    import torch
    import zenoh

    from gcs.assets import shipped_metric_student, shipped_policy
    from gcs.depth import make_backend
    from gcs.pilot.pipeline import FrameSlot, Pipeline
    from gcs.pilot.reflex import Reflex, ReflexConfig
    from gcs.policy.files import Policy, load_policy, make_contract
    from gcs.policy.net import DPPONet
    from shared.grid import ActionGrid
    from shared.messages import Sequencer, encode
    from shared.transport import ZenohOptions, open_session

    torch.set_num_threads(1)
    grid = ActionGrid()
    reflex: Reflex | None = None
    policy: Any
    if depth_name == "pilot":
        # The pilot as it flies: shipped policy and metric student, the reflex with its memory.
        depth = make_backend("student", shipped_metric_student(), threads=1, device=device)
        policy, note = load_policy(str(shipped_policy()), device=device), ""
        reflex = Reflex(ReflexConfig(), grid)
    else:
        depth, note = make_depth(depth_name, tmp, device)
        net = DPPONet(channels_last=True).eval().to(device)
        policy = Policy(net, make_contract(), path="dppo-untrained")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    lat: list[float] = []
    stages: dict[str, list[float]] = {}
    with open_session(ZenohOptions(listen=[endpoint], multicast=False, shared_memory=_shm())) as s:
        if hasattr(depth, "attach"):
            depth.attach(s, KEYS.truth_depth())
        slot = FrameSlot(s, KEYS.camera())
        pipe = Pipeline(depth, policy, reflex=reflex)
        cmd = s.declare_publisher(KEYS.cmd("pilot"), encoding=zenoh.Encoding.APPLICATION_JSON)
        seq = Sequencer()
        pub = subprocess.Popen(
            [sys.executable, __file__, "--publisher", endpoint, str(fps), str(seconds + 1.0),
             str(int(depth_name == "sim-truth"))],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        # The publisher ends by itself after its seconds; an interrupted run ends it now.
        try:
            # Warm-up: the first frames pay one-off costs (allocator, oneDNN kernels); not measured.
            idx, warm, t_end = 0, 0, None
            while pub.poll() is None or slot.latest() is not None:
                f = slot.take_newer(idx, 1.5)
                if f is None:
                    break
                idx = f.index
                d = pipe.decide(f)
                if d is None:
                    continue
                rc = grid.rc_command(d.action, 0.5)
                cmd.put(encode(seq.stamp(rc)))
                now = time.monotonic_ns()
                if reflex is not None:
                    reflex.flown()  # as gcs fly's step loop reports each flown move: the memory acts
                warm += 1
                if warm == 10:
                    base_overwritten = slot.overwritten
                    base_received = slot.received
                    t_end = time.monotonic() + seconds
                if warm <= 10:
                    continue
                lat.append((now - f.arrival_ns) / 1e6)
                for k, v in d.latency_ms.items():
                    stages.setdefault(k, []).append(v)
                if t_end is not None and time.monotonic() > t_end:
                    break
            received = slot.received - base_received
            dropped = slot.overwritten - base_overwritten
            pub.wait(20)
        finally:
            if pub.poll() is None:
                pub.terminate()
                pub.wait(5)
        slot.close()
        if hasattr(depth, "close"):
            depth.close()
    arr = np.asarray(lat)
    return {
        "depth": depth_name,
        "device": device,
        "fps_in": fps,
        "decisions": len(arr),
        "frames": received,
        "dropped": dropped,
        "bad": pipe.drops.total,
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "stages_p50_ms": {k: round(float(np.percentile(v, 50)), 2) for k, v in stages.items()},
        "note": note,
        "reflex": dict(reflex.counts) if reflex is not None else None,
        "remembered": reflex.remembered if reflex is not None else None,
    }


def forward_bench(iters: int, device: str = "cpu") -> list[dict[str, Any]]:
    import torch

    from gcs.policy.net import DPPONet

    torch.set_num_threads(1)
    x = torch.randint(0, 256, (1, 1, 128, 128), dtype=torch.uint8)
    cuda = device.startswith("cuda")
    rows = []
    for bf16 in (False, True):
        for cl in (False, True):
            net = DPPONet(channels_last=cl, bf16=bf16).eval().to(device)
            with torch.inference_mode():
                for _ in range(20):
                    net(x.to(device))
                ts = []
                for _ in range(iters):
                    t0 = time.perf_counter_ns()
                    # As the pilot does: the view goes to the device, the logits come back.
                    logits, _ = net(x.to(device))
                    logits = logits.cpu()
                    ts.append((time.perf_counter_ns() - t0) / 1e6)
            assert logits.dtype == torch.float32
            rows.append(
                {
                    "device": device + ("" if cuda else ", 1 thread"),
                    "precision": "bf16 autocast" if bf16 else "fp32",
                    "layout": "channels_last" if cl else "contiguous",
                    "p50_ms": float(np.percentile(ts, 50)),
                    "p99_ms": float(np.percentile(ts, 99)),
                }
            )
    return rows


def cpu_flags() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "?"
    flags = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    have = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f" {f}" in flags]
    model = next(
        (ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "?"
    )
    return f"{model} ({', '.join(have) or 'no avx2'})"


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--publisher":
        publisher(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5] == "1")
        return 0
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per configuration")
    ap.add_argument("--iters", type=int, default=300, help="policy forward passes per variant")
    ap.add_argument(
        "--depth",
        nargs="+",
        default=["pilot", "student", "sim-truth"],
        choices=["pilot", "student", "sim-truth"],
        help="configurations (module doc; default: pilot student sim-truth)",
    )
    ap.add_argument("--fps", nargs="+", type=float, default=[15.0, 30.0])
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--device", default="auto", help="the GPU for the CUDA rows (default: auto)")
    ap.add_argument(
        "--no-zenoh-shm", action="store_true", help="Zenoh's shared-memory transport off (default: on)"
    )
    args = ap.parse_args()
    os.environ["MAVNAV_BENCH_SHM"] = "0" if args.no_zenoh_shm else "1"
    from gcs.device import describe_device, resolve_device

    gpu = resolve_device(args.device)
    devices = ["cpu"] + ([str(gpu)] if gpu.type == "cuda" else [])
    from gcs.provenance import short_commit

    commit = short_commit()
    load0 = os.getloadavg()
    shm = "off" if args.no_zenoh_shm else "on"
    print(f"# bench/pilot.py  commit {commit}  cpus {os.cpu_count()}  {cpu_flags()}  zenoh shm {shm}")
    print(f"# load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} (the machine is shared)")
    print(
        f"# device: {describe_device(gpu)}" if gpu.type == "cuda" else "# no CUDA device: CUDA rows skipped"
    )
    results: dict[str, Any] = {"commit": commit, "load_before": load0, "pipeline": [], "forward": []}
    with tempfile.TemporaryDirectory() as td:
        for device in devices:
            for depth in args.depth:
                for fps in args.fps:
                    # sim-truth computes nothing on a device: its row would repeat the CPU one.
                    if device != "cpu" and depth == "sim-truth":
                        continue
                    r = run_pipeline(depth, fps, args.seconds, Path(td), device)
                    results["pipeline"].append(r)
    print(
        "\n## frame received -> command published (decode + depth + view + policy [+ reflex] + put), "
        "1 torch thread"
    )
    cols = (
        "depth | device | fps in | decisions | frames | dropped (stale) | bad | p50 ms | p99 ms "
        "| stage p50 ms | note"
    )
    print(f"| {cols} |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results["pipeline"]:
        st = ", ".join(f"{k} {v}" for k, v in r["stages_p50_ms"].items() if k != "wait")
        print(
            f"| {r['depth']} | {r['device']} | {r['fps_in']:.0f} | {r['decisions']} | {r['frames']} "
            f"| {r['dropped']} | {r['bad']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {st} | {r['note']} |"
        )
    for device in devices:
        results["forward"] += forward_bench(args.iters, device)
    print("\n## D-PPO policy forward alone, batch 1 (logits fp32 in every case)")
    print("| device | precision | layout | p50 ms | p99 ms |")
    print("|---|---|---|---|---|")
    for r in results["forward"]:
        print(f"| {r['device']} | {r['precision']} | {r['layout']} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} |")
    load1 = os.getloadavg()
    results["load_after"] = load1
    print(f"\n# load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    print("# targets: student + policy p50 <= 20 ms, p99 <= 50 ms (the pilot row: the same targets)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted: bench/pilot.py stopped before it finished", file=sys.stderr)
        sys.exit(130)
