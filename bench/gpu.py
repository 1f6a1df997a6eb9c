"""GPU benchmark in one go: depth, frame -> command and the PPO update on CUDA when there is one.

    python bench/gpu.py                    # every section, CUDA rows when torch sees a GPU
    python bench/gpu.py --quick            # fewer frames (a smoke run)
    python bench/gpu.py --json out.json    # also write the figures

Meant for a GPU machine that has its own torch and Python and takes little with it: besides
torch and numpy it needs only the light packages the measured code imports (opencv-python-headless,
msgspec, safetensors; transformers for Depth Anything; stable-baselines3 and gymnasium for the
PPO update). No pybullet, no onnxruntime, no Zenoh: a section whose package is missing is skipped
and says so. On a machine without CUDA it prints the CPU rows and marks the CUDA rows skipped.

1. Depth per 960x720 frame (the Tello's), preprocessing included: Depth Anything V2-Small
   (its real architecture with random weights, 24.8 M parameters: same compute as the trained
   one; none can be downloaded here) at 518 and 252 px short side, fp32 / fp16 / bf16 autocast;
   the student (shipped weights) fp32 / fp16 / bf16. Reduced precision is judged on the student,
   whose weights are real: the output's error against fp32, the policy view's largest change and
   how often the shipped policy picks the same action.
2. Frame -> command with depth in the loop: 960x720 JPEG frames arrive at 30 fps from a thread;
   the pilot's stages run in process on the newest frame (decode, depth, view, policy, rc
   command); latency from a frame's arrival to its command.
3. The PPO update: SB3's ``PPO.train()`` on a synthetic 512-sample rollout (2 envs x 256 steps)
   with the trainer's settings (4 epochs of 256-sample minibatches, bf16 trunk, channels-last),
   on the CPU with its thread count stated and on the GPU.

Targets (the GPU issue): Depth Anything V2-Small at 518 px <= 15 ms p50 on a datacentre GPU;
frame -> command with Depth Anything on 960x720 frames p50 <= 40 ms at 30 fps; the PPO update
GPU against this machine's CPU.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FRAME_HW = (720, 960)
ROWS: list[dict[str, Any]] = []


def row(section: str, **fields: Any) -> None:
    ROWS.append({"section": section, **fields})
    print(f"  {section}: " + ", ".join(f"{k} {_fmt(v)}" for k, v in fields.items()), flush=True)


def _fmt(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def skip(section: str, why: str) -> None:
    row(section, skipped=why)


def timed(fn: Callable[[], Any], iters: int, warmup: int, cuda: bool) -> tuple[float, float]:
    """(p50, p99) ms of ``fn``; on CUDA each call is synchronised (a frame's result is needed at once)."""
    for _ in range(warmup):
        fn()
    if cuda:
        torch.cuda.synchronize()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        ts.append(1e3 * (time.perf_counter() - t0))
    return float(np.percentile(ts, 50)), float(np.percentile(ts, 99))


def hallway_frame(i: int, hw: tuple[int, int] = FRAME_HW) -> np.ndarray:
    """A corridor-like RGB frame (texture, perspective shading, a moving free centre)."""
    import cv2

    h, w = hw
    xx = np.mgrid[0:h, 0:w][1].astype(np.float32)
    cx = w / 2 + 0.1 * w * np.sin(i / 7)
    dist = np.clip(1.0 + 8.0 * (1.0 - np.abs(xx - cx) / (w / 2)) ** 2, 0.5, 9.0)
    small = np.random.default_rng(i).integers(0, 60, (h // 16, w // 16, 3), dtype=np.uint8)
    tex = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    return np.clip((200 - 18 * dist)[..., None] + tex, 0, 255).astype(np.uint8)


def devices(want: str) -> list[torch.device]:
    from gcs.device import resolve_device

    out = [torch.device("cpu")]
    gpu = resolve_device(want)
    if gpu.type == "cuda":
        out.append(gpu)
    return out


# ---------------------------------------------------------------- 1. depth


def bench_depth(devs: list[torch.device], args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    frame = hallway_frame(0)
    try:
        from gcs.depth import make_backend
    except ImportError as e:
        skip("depth", f"missing {e.name}")
        return {}
    # The student: shipped weights, every precision, and its error against fp32 (real weights).
    for dev in devs:
        for amp in (None, "fp16", "bf16"):
            try:
                st = make_backend("student", device=dev, amp=amp)
                p50, p99 = timed(functools.partial(st.estimate, frame), args.iters, 10, dev.type == "cuda")
                row(
                    "depth",
                    backend="student",
                    device=str(dev),
                    precision=amp or "fp32",
                    p50_ms=p50,
                    p99_ms=p99,
                )
            except (RuntimeError, ImportError) as e:
                skip("depth", f"student {dev} {amp}: {type(e).__name__}: {str(e)[:120]}")
    if len(devs) == 1:
        skip("depth", "CUDA rows: torch sees no CUDA device")
    accuracy = student_precision(devs[-1])
    try:
        from gcs.depth.anything import save_random_model
        from gcs.depth.da_keys import v2_small_config_dict

        d = tmp / "da-v2-small-random"
        save_random_model(d, v2_small_config_dict())
    except ImportError as e:
        skip("depth", f"Depth Anything: missing {e.name} (pip install transformers)")
        return accuracy
    for dev in devs:
        cuda = dev.type == "cuda"
        sizes = (518, 252) if cuda or args.cpu_518 else (252,)
        for size in sizes:
            for prec, bf16 in (("fp32", False), ("fp16", None), ("bf16", True)):
                if not cuda and prec == "fp16":
                    continue  # the CPU's reduced precision is bf16 (fp16 autocast is not faster there)
                da = make_backend("depth-anything", d, input_size=size, bf16=bf16, device=dev)
                h, w = da.input_hw(*FRAME_HW)  # type: ignore[attr-defined]
                iters = args.da_iters if cuda else max(2, args.da_iters // 10)
                p50, p99 = timed(functools.partial(da.estimate, frame), iters, 3 if cuda else 1, cuda)
                row("depth", backend="depth-anything V2-S", device=str(dev), precision=prec,
                    net_input=f"{w}x{h}", p50_ms=p50, p99_ms=p99)  # fmt: skip
                del da
                if cuda:
                    torch.cuda.empty_cache()
    return accuracy


def student_precision(dev: torch.device) -> dict[str, Any]:
    """The student's fp16/bf16 outputs against fp32 on ``dev`` (real weights), and the policy's actions."""
    from gcs.depth import make_backend
    from gcs.policy.files import load_policy
    from shared.view import depth_to_view, view_to_uint8

    frames = [hallway_frame(i) for i in range(24)]
    ref = make_backend("student", device=dev)
    policy = load_policy(REPO / "models" / "policy" / "dppo.pt", None, device=dev)
    out: dict[str, Any] = {}
    base = [ref.estimate(f) for f in frames]
    base_views = [view_to_uint8(depth_to_view(b, "inverse", ref.span_min)) for b in base]
    base_actions = [policy.act(v)[0] for v in base_views]
    for amp in ("fp16", "bf16"):
        try:
            b = make_backend("student", device=dev, amp=amp)
            outs = [b.estimate(f) for f in frames]
        except RuntimeError as e:
            skip("student precision", f"{dev} {amp}: {str(e)[:120]}")
            continue
        rel = max(float(np.abs(o - r).max() / (np.ptp(r) + 1e-9)) for o, r in zip(outs, base, strict=True))
        views = [view_to_uint8(depth_to_view(o, "inverse", ref.span_min)) for o in outs]
        dview = max(
            int(np.abs(v.astype(int) - w.astype(int)).max()) for v, w in zip(views, base_views, strict=True)
        )
        same = float(np.mean([policy.act(v)[0] == a for v, a in zip(views, base_actions, strict=True)]))
        out[amp] = {"max_rel_err": rel, "max_view_diff_u8": dview, "same_action": same}
        row("student precision", device=str(dev), precision=amp, frames=len(frames),
            max_err_over_range=rel, max_view_diff_u8=dview, same_action=same)  # fmt: skip
    return out


# ---------------------------------------------------------------- 2. frame -> command


def bench_loop(dev: torch.device, depth_name: str, seconds: float, tmp: Path, da_size: int) -> None:
    import cv2

    from gcs.depth import make_backend
    from gcs.pilot.heuristic import HeuristicPolicy  # noqa: F401 - import check: the pilot's package
    from gcs.policy.files import load_policy, make_contract
    from shared.grid import ActionGrid
    from shared.view import depth_to_view, view_to_uint8

    if depth_name == "depth-anything":
        depth = make_backend("depth-anything", tmp / "da-v2-small-random", input_size=da_size, device=dev)
    else:
        depth = make_backend("student", device=dev)
    policy = load_policy(
        REPO / "models" / "policy" / "dppo.pt", make_contract(), channels_last=True, device=dev
    )
    grid = ActionGrid()
    jpegs = [cv2.imencode(".jpg", hallway_frame(i)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
             for i in range(30)]  # fmt: skip
    cond = threading.Condition()
    slot: list[tuple[int, int, bytes]] = []  # (index, arrival ns, jpeg): the newest only
    stop = threading.Event()

    def camera() -> None:
        n, t0 = 0, time.monotonic()
        while not stop.is_set():
            with cond:
                slot[:] = [(n + 1, time.monotonic_ns(), jpegs[n % len(jpegs)])]
                cond.notify_all()
            n += 1
            time.sleep(max(0.0, t0 + n / 30.0 - time.monotonic()))

    def decide(jpeg: bytes) -> None:
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert bgr is not None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        view = view_to_uint8(depth_to_view(depth.estimate(rgb), depth.kind, depth.span_min))
        action, _ = policy.act(view)
        grid.rc_command(action, 0.5)

    def newer(after: int) -> bool:
        return bool(slot) and slot[0][0] > after

    for i in range(5):  # warm-up, as the pilot does before take-off
        decide(jpegs[i])
    th = threading.Thread(target=camera, daemon=True)
    th.start()
    lat: list[float] = []
    last, frames0 = 0, None
    t_end = time.monotonic() + seconds
    try:
        while time.monotonic() < t_end:
            with cond:
                cond.wait_for(functools.partial(newer, last), timeout=1.0)
                if not slot or slot[0][0] <= last:
                    continue
                idx, arrival, jpeg = slot[0]
            frames0 = frames0 or idx
            decide(jpeg)
            lat.append((time.monotonic_ns() - arrival) / 1e6)
            last = idx
    finally:
        stop.set()
        th.join(2)
    frames = last - (frames0 or last) + 1
    label = depth_name + (f" {da_size}px" if depth_name != "student" else "")
    p50, p99 = float(np.percentile(lat, 50)), float(np.percentile(lat, 99))
    row("frame->command", device=str(dev), depth=label, fps_in=30, decisions=len(lat), frames=frames,
        p50_ms=p50, p99_ms=p99)  # fmt: skip


# ---------------------------------------------------------------- 3. the PPO update


def bench_update(dev: torch.device, reps: int) -> None:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    from gcs.policy.net import obs_space
    from gcs.train.config import TrainConfig
    from gcs.train.policy import FastCnnPolicy, policy_kwargs

    class Views(gym.Env[np.ndarray, np.int64]):
        observation_space = obs_space()
        action_space = gym.spaces.Discrete(49)

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action: np.int64) -> Any:
            return self.observation_space.sample(), 0.0, False, False, {}

    cfg = TrainConfig()
    n_envs, n_steps = 2, 256
    model = PPO(FastCnnPolicy, DummyVecEnv([Views] * n_envs), n_steps=n_steps, batch_size=cfg.batch_size,
                n_epochs=cfg.n_epochs, learning_rate=cfg.learning_rate, clip_range=cfg.clip_range,
                ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, target_kl=None,
                policy_kwargs=policy_kwargs(cfg.bf16, cfg.channels_last), device=dev, seed=0)  # fmt: skip
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    buf = model.rollout_buffer
    with torch.no_grad():
        buf.reset()
        for _ in range(n_steps):
            obs = rng.integers(0, 256, (n_envs, 1, 128, 128), dtype=np.uint8)
            actions, values, logp = model.policy(torch.as_tensor(obs, device=dev))
            buf.add(obs, actions.cpu().numpy()[:, None], rng.normal(size=n_envs).astype(np.float32),
                    np.zeros(n_envs, np.float32), values, logp)  # fmt: skip
        buf.compute_returns_and_advantage(values, np.zeros(n_envs, bool))
    cuda = dev.type == "cuda"
    model._current_progress_remaining = 1.0
    p50, _ = timed(model.train, reps, 1, cuda)
    threads = f", {torch.get_num_threads()} torch threads" if not cuda else ""
    row("PPO update", device=f"{dev}{threads}", samples=n_envs * n_steps, epochs=cfg.n_epochs,
        minibatch=cfg.batch_size, bf16=cfg.bf16, p50_s=p50 / 1e3)  # fmt: skip


# ---------------------------------------------------------------- main


def header() -> dict[str, Any]:
    from gcs.device import cpu_has_bf16, describe_device
    from gcs.provenance import short_commit

    info: dict[str, Any] = {
        "commit": short_commit(),
        "host": platform.node(),
        "cpu": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "cpu_bf16": cpu_has_bf16(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "load": os.getloadavg(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(f"# bench/gpu.py  commit {info['commit']}  {info['host']}  {info['time']}")
    print(f"# torch {torch.__version__} (CUDA {torch.version.cuda}), {os.cpu_count()} CPUs, "
          f"CPU bf16 {info['cpu_bf16']}, load {info['load'][0]:.2f}")  # fmt: skip
    print(f"# {describe_device(torch.device('cpu'))}")
    if torch.cuda.is_available():
        for i in range(torch.cuda.device_count()):
            print(f"# {describe_device(torch.device('cuda', i))}")
    else:
        print("# no CUDA device: CUDA rows skipped")
    return info


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--device", default="auto", help="the GPU to measure besides the CPU (default: auto)")
    ap.add_argument(
        "--threads", type=int, default=os.cpu_count() or 1, help="CPU torch threads (default: all)"
    )
    ap.add_argument("--iters", type=int, default=200, help="timed frames per student row")
    ap.add_argument("--da-iters", type=int, default=50, help="timed frames per Depth Anything row on CUDA")
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per frame->command row")
    ap.add_argument("--reps", type=int, default=5, help="timed PPO updates per device")
    ap.add_argument("--cpu-518", action="store_true", help="also Depth Anything at 518 px on the CPU (slow)")
    ap.add_argument("--quick", action="store_true", help="few frames everywhere (a smoke run)")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args()
    if args.quick:
        args.iters, args.da_iters, args.seconds, args.reps = 20, 10, 2.0, 1
    import logging

    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    info = header()
    devs = devices(args.device)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        print("\n## 1. depth per 960x720 frame (preprocessing included)")
        accuracy = bench_depth(devs, args, tmp)
        print("\n## 2. frame -> command, 960x720 JPEG at 30 fps, depth + view + D-PPO policy + rc command")
        for dev in devs:
            loops = [("student", 0)]
            if dev.type == "cuda":
                loops += [("depth-anything", 518), ("depth-anything", 252)]
            for name, size in loops:
                try:
                    bench_loop(dev, name, args.seconds, tmp, size)
                except (ImportError, FileNotFoundError) as e:
                    skip("frame->command", f"{dev} {name}: {type(e).__name__}: {e}")
        if len(devs) == 1:
            skip(
                "frame->command",
                "CUDA rows (student, Depth Anything 518 and 252 px): torch sees no CUDA device",
            )
        print(f"\n## 3. PPO update, synthetic 512-sample rollout (CPU: {args.threads} torch threads)")
        for dev in devs:
            try:
                bench_update(dev, args.reps)
            except ImportError as e:
                skip("PPO update", f"missing {e.name} (pip install stable-baselines3 gymnasium)")
                break
        if len(devs) == 1:
            skip("PPO update", "CUDA row: torch sees no CUDA device")
    print("\n# targets: Depth Anything V2-S 518 px p50 <= 15 ms (datacentre GPU); frame->command with "
          "Depth Anything p50 <= 40 ms at 30 fps; PPO update GPU vs CPU")  # fmt: skip
    if args.json:
        args.json.write_text(
            json.dumps({"info": info, "student_precision": accuracy, "rows": ROWS}, indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
