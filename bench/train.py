"""Training benchmark: end-to-end PPO env steps/s on the real simulator, and what each CPU choice buys.

    .venv/bin/python bench/train.py                  # the full table (about 10 minutes here)
    .venv/bin/python bench/train.py --steps 1024     # quicker, noisier
    .venv/bin/python bench/train.py --json out.json  # also write the figures as JSON

Settings: 1 local worker, 2 local workers (spawned SubprocVecEnv), and 2 remote workers
(``python -m sim worker``) over Zenoh on loopback. "ours" is the shipped configuration: bf16
autocast trunk, channels-last convs, uint8 rollout buffer, 4 epochs of 256-sample minibatches,
KL early stop at 0.03. Each optimisation is switched off alone (2 local workers), and all together
("SB3 defaults": fp32, NCHW, float32 buffer, 10 epochs of 64, no KL stop) in every setting.
Steps/s counts env steps over the whole ``learn`` (rollouts + updates) after start-up.

T/E (``--te``, also part of the full table): the env-only rate E of the same 2 spawned workers
(random actions, no learner) and the end-to-end PPO rate T ("ours", 2 local workers), measured
back to back on sim-truth and with the student depth network in the loop (the trainer's
``estimator``: the pilot's 320x240 JPEG path). T/E is how much of the simulators' speed training
keeps. Collection and update alternate (SB3's ``learn``), so T/E is bounded by the update's share
of the learner's time, printed beside it (collect / update seconds). T is measured twice on each
depth: SB3's batched collection (the default) and the trainer's pipelined one (``collect``).

Also measured in isolation: one PPO epoch over a 512-sample rollout (forward + backward +
Adam) for bf16 / channels-last on and off, and the rollout buffer's observation memory.
The machine is shared: the load average is printed with the figures.
Target: >= 40 env steps/s end to end on this 2-core CPU.

With a CUDA device (``--device``, default ``auto``) the micro-benchmark also runs there, and the
end-to-end "ours" row is repeated with the learner on the GPU (``gcs train --device``; the
simulator workers stay CPU processes); the GPU issue wants that row >= the CPU one on the same
machine. Without one the CUDA rows are skipped and the output says so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

OURS: dict[str, Any] = dict(
    bf16=True, channels_last=True, uint8_buffer=True, n_epochs=4, batch_size=256, target_kl=0.03
)
SB3_DEFAULTS: dict[str, Any] = dict(
    bf16=False, channels_last=False, uint8_buffer=False, n_epochs=10, batch_size=64, target_kl=None
)
ABLATIONS: list[tuple[str, dict[str, Any]]] = [
    ("ours", {}),
    ("bf16 off", {"bf16": False}),
    ("channels_last off", {"channels_last": False}),
    ("uint8 buffer off", {"uint8_buffer": False}),
    ("10 epochs x 64 (SB3 default)", {"n_epochs": 10, "batch_size": 64}),
    ("KL early stop off", {"target_kl": None}),
]


def load() -> str:
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_train(
    setting: str, opts: dict[str, Any], steps: int, arena: str, seed: int, device: str = "cpu"
) -> dict[str, Any]:
    from gcs.train.config import TrainConfig
    from gcs.train.trainer import train
    from shared.transport import ZenohOptions

    n_envs = 1 if setting == "1 local" else 2
    base: dict[str, Any] = dict(
        env_kwargs={"arena": arena, "mode": "step"},
        total_steps=steps,
        n_steps=512 // n_envs,
        seed=seed,
        checkpoint_every=10**9,
        lr_schedule="constant",
        **{**OURS, **opts},
    )
    workers: list[subprocess.Popen[bytes]] = []
    zopts = None
    if setting == "2 remote":
        ep = f"tcp/127.0.0.1:{free_port()}"
        pool = f"bench{os.getpid()}"
        zopts = ZenohOptions(listen=[ep], multicast=False)
        for i in range(2):
            workers.append(
                subprocess.Popen(
                    [sys.executable, "-m", "sim", "worker", "--pool", pool, "--index", str(i),
                     "--arena", arena, "--no-multicast", "--connect", ep],
                    cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                )
            )  # fmt: skip
        base.update(workers=0, remote_workers=2, pool=pool, discover_timeout_s=120.0)
    else:
        base.update(workers=n_envs)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.monotonic()
            res = train(TrainConfig(**base), Path(tmp), progress=False, zenoh_opts=zopts, device=device)
            total = time.monotonic() - t0
    finally:
        for w in workers:
            w.terminate()
        for w in workers:
            try:
                w.wait(10)
            except subprocess.TimeoutExpired:
                w.kill()
    return {
        "setting": setting,
        "sps": res.sps,
        "learn_s": res.wall_s,
        "collect_s": res.collect_s,
        "update_s": res.update_s,
        "total_s": total,
        "steps": res.steps,
    }


#: The trainer's ``estimator`` for the "student in the loop" rows: the pilot's own path.
STUDENT_ESTIMATOR: dict[str, Any] = {"depth": "student", "engine": "onnxruntime"}


def env_rate(steps: int, arena: str, seed: int, estimator: dict[str, Any] | None = None) -> dict[str, Any]:
    """E: env steps/s of 2 spawned workers stepping random actions (no learner), after start-up."""
    import numpy as np

    from gcs.train.config import TrainConfig
    from gcs.train.envs import make_local_vec_env

    cfg = TrainConfig(env_kwargs={"arena": arena, "mode": "step"}, workers=2, estimator=estimator)
    venv = make_local_vec_env(cfg.env_id, cfg.env_make_kwargs(), 2, estimator=estimator)
    try:
        venv.seed(seed)
        venv.reset()
        rng = np.random.default_rng(seed)
        for _ in range(8):  # warm-up: first renders, onnxruntime sessions
            venv.step(rng.integers(0, 49, 2))
        t0 = time.monotonic()
        n = 0
        while n < steps:
            venv.step(rng.integers(0, 49, 2))
            n += 2
        dt = time.monotonic() - t0
    finally:
        venv.close()
    return {"eps": n / dt, "steps": n, "wall_s": dt}


def te_rows(steps: int, arena: str, seed: int) -> list[dict[str, Any]]:
    """E and T side by side (sim-truth, then the student in the loop), each with the load after it.

    T is measured twice on each depth, back to back: SB3's batched collection (the default: every
    worker steps, then one forward pass) and the trainer's pipelined collection (one half of the
    envs steps while the other half's next actions are computed), the update on every CPU both
    times, with the split of the learner's time between collecting and updating.
    """
    rows = []
    for depth, est in (("sim-truth", None), ("student (pilot path)", STUDENT_ESTIMATOR)):
        e = env_rate(steps, arena, seed, est)
        load_e = load()
        for collect in ("batched", "pipelined"):
            opts: dict[str, Any] = {"collect": collect}
            if est:
                opts["estimator"] = est
            t = run_train("2 local", opts, steps, arena, seed)
            rows.append(
                {
                    "depth": depth,
                    "collect": collect,
                    "E": e["eps"],
                    "T": t["sps"],
                    "ratio": t["sps"] / e["eps"],
                    "collect_s": t["collect_s"],
                    "update_s": t["update_s"],
                    "learn_s": t["learn_s"],
                    "load_e": load_e,
                    "load_t": load(),
                }
            )
            r = rows[-1]
            print(
                f"| {depth} | {collect} | {r['E']:.1f} | {r['T']:.1f} | {r['ratio']:.2f} "
                f"| {r['collect_s']:.1f} / {r['update_s']:.1f} / {r['learn_s']:.1f} "
                f"| {load_e} / {r['load_t']} |",
                flush=True,
            )
    return rows


def collect_ab(reps: int, arena: str, seed: int) -> dict[str, Any]:
    """Collection alone, batched against pipelined, on one learner and the same 2 spawned workers.

    Rollouts of 512 steps (256 per env) alternate between the two modes, the order flipping each
    repetition, with no update between them (the policy stays its random init): the paired
    difference of their rates is the pipelining's effect, free of the update's noise.
    """
    import numpy as np
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from gcs.train.config import TrainConfig
    from gcs.train.envs import make_local_vec_env
    from gcs.train.trainer import LearnerPPO, _stop_local_workers, build_model
    from gcs.train.wrappers import ScaledRewardMonitor

    class _Nop(BaseCallback):
        def _on_step(self) -> bool:
            return True

    torch.set_num_threads(1)
    cfg = TrainConfig(env_kwargs={"arena": arena, "mode": "step"}, workers=2, n_steps=256, seed=seed)
    monitor = ScaledRewardMonitor(make_local_vec_env(cfg.env_id, cfg.env_make_kwargs(), 2), cfg.reward_scale)
    try:
        model = build_model(cfg, monitor)
        assert isinstance(model, LearnerPPO)
        _, cb = model._setup_learn(10**9, _Nop())
        cb.on_training_start(locals(), globals())
        rates: dict[str, list[float]] = {"batched": [], "pipelined": []}
        for rep in range(reps):
            for mode in ("batched", "pipelined") if rep % 2 == 0 else ("pipelined", "batched"):
                model.pipeline = mode == "pipelined"
                t0 = time.perf_counter()
                model.collect_rollouts(model.env, cb, model.rollout_buffer, 256)  # type: ignore[arg-type]
                rates[mode].append(512 / (time.perf_counter() - t0))
    except KeyboardInterrupt:
        _stop_local_workers(monitor.venv)  # the Ctrl-C reached the workers too: nothing to read
        raise
    finally:
        monitor.close()
    d = np.array(rates["pipelined"]) - np.array(rates["batched"])
    return {
        "reps": reps,
        **{f"{m}_mean": float(np.mean(v)) for m, v in rates.items()},
        **{f"{m}_sd": float(np.std(v, ddof=1)) for m, v in rates.items()},
        "diff_mean": float(d.mean()),
        "diff_se": float(d.std(ddof=1) / np.sqrt(len(d))),
        "rates": rates,
        "load": load(),
    }


def micro_update(samples: int = 512, reps: int = 3, device: str = "cpu") -> list[dict[str, Any]]:
    """One PPO epoch (minibatches of 256) over ``samples`` uint8 views: forward, backward, Adam step."""
    import gymnasium as gym
    import numpy as np
    import torch

    from gcs.train.policy import FastCnnPolicy, policy_kwargs

    torch.set_num_threads(1)
    obs_space = gym.spaces.Box(0, 255, (1, 128, 128), np.uint8)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.integers(0, 256, (samples, 1, 128, 128), dtype=np.uint8)).to(device)
    acts = torch.from_numpy(rng.integers(0, 49, samples)).to(device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    rows = []
    for bf16 in (False, True):
        for cl in (False, True):
            pol = FastCnnPolicy(obs_space, gym.spaces.Discrete(49), lambda _: 3e-4, **policy_kwargs(bf16, cl))
            pol.to(device)
            best = float("inf")
            for _ in range(reps + 1):
                sync()
                t0 = time.perf_counter()
                for i in range(0, samples, 256):
                    values, logp, ent = pol.evaluate_actions(obs[i : i + 256], acts[i : i + 256])
                    loss = -(logp.mean()) + values.pow(2).mean() - 0.01 * ent.mean()  # type: ignore[union-attr]
                    pol.optimizer.zero_grad()
                    loss.backward()
                    pol.optimizer.step()
                sync()
                best = min(best, time.perf_counter() - t0)
            with torch.no_grad():
                t0 = time.perf_counter()
                for _ in range(50):
                    pol(obs[:2])
                sync()
                fwd = (time.perf_counter() - t0) / 50
            rows.append(
                {
                    "device": device,
                    "bf16": bf16,
                    "channels_last": cl,
                    "epoch_s": best,
                    "rollout_forward_ms": fwd * 1e3,
                }
            )
    return rows


def buffer_memory(n_steps: int = 256, n_envs: int = 2) -> dict[str, float]:
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.buffers import RolloutBuffer

    from gcs.train.policy import Float32RolloutBuffer

    space = gym.spaces.Box(0, 255, (1, 128, 128), np.uint8)
    out = {}
    for name, cls in (("uint8", RolloutBuffer), ("float32", Float32RolloutBuffer)):
        b = cls(n_steps, space, gym.spaces.Discrete(49), n_envs=n_envs)
        out[name] = b.observations.nbytes / 2**20
    return out


def main() -> int:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--steps", type=int, default=2048, help="env steps per measurement")
    ap.add_argument("--arena", default="meta")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="only ours vs SB3 defaults, 2 local workers")
    ap.add_argument("--te", action="store_true", help="only T/E: env-only rate E against PPO's rate T")
    ap.add_argument(
        "--collect-ab",
        type=int,
        metavar="REPS",
        help="only collection, batched against pipelined: REPS paired rollouts of 512 steps",
    )
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--device", default="auto", help="the GPU for the CUDA rows (default: auto)")
    args = ap.parse_args()
    import logging

    logging.basicConfig(level=logging.WARNING)
    import torch

    from gcs.device import describe_device, resolve_device
    from gcs.provenance import short_commit

    gpu = resolve_device(args.device)
    devices = ["cpu"] + ([str(gpu)] if gpu.type == "cuda" else [])
    commit = short_commit()

    print(
        f"# bench/train.py  commit {commit}  {platform.node()}  {platform.processor() or platform.machine()}"
    )
    print(
        f"# torch {torch.__version__}, {os.cpu_count()} CPUs, load average at start {load()}, "
        f"{args.steps} steps each"
    )
    print(
        f"# learner device: {describe_device(gpu)}"
        if gpu.type == "cuda"
        else "# no CUDA device: CUDA rows skipped"
    )
    results: dict[str, Any] = {
        "commit": commit,
        "load_start": load(),
        "steps": args.steps,
        "runs": [],
    }
    if args.collect_ab:
        ab = collect_ab(args.collect_ab, args.arena, args.seed)
        print(
            f"\nCollection alone, 2 spawned workers, arena {args.arena}, "
            f"{ab['reps']} paired rollouts of 512 steps:"
        )
        print("| collection | env steps/s (mean +- sd) |\n|---|---|")
        for m in ("batched", "pipelined"):
            print(f"| {m} | {ab[m + '_mean']:.1f} +- {ab[m + '_sd']:.1f} |")
        print(
            f"pipelined - batched: {ab['diff_mean']:+.1f} +- {ab['diff_se']:.1f} steps/s (paired, +- SE); "
            f"load avg {ab['load']}"
        )
        if args.json:
            args.json.write_text(json.dumps({**results, "collect_ab": ab}, indent=1))
        return 0

    mem = buffer_memory()
    print(
        f"\nRollout buffer observations (256 steps x 2 envs): uint8 {mem['uint8']:.0f} MiB, "
        f"float32 {mem['float32']:.0f} MiB"
    )
    results["buffer_mib"] = mem
    if args.te or not args.quick:
        print(
            f"\nT/E: env-only E (2 spawned workers, random actions) and end-to-end PPO T, arena {args.arena}:"
        )
        print(
            "| depth | collection | E env steps/s | T PPO steps/s | T/E "
            "| collect / update / learn (s) | load avg (after E / after T) |"
        )
        print("|---|---|---|---|---|---|---|")
        results["te"] = te_rows(args.steps, args.arena, args.seed)
        if args.te:
            results["load_end"] = load()
            if args.json:
                args.json.write_text(json.dumps(results, indent=1))
            return 0
    if not args.quick:
        print(
            "\nOne PPO epoch over 512 samples (minibatch 256, 1 thread), and the rollout forward (2 views):"
        )
        print("| device | bf16 | channels_last | epoch (s) | rollout forward (ms) |\n|---|---|---|---|---|")
        for device in devices:
            for r in micro_update(device=device):
                print(
                    f"| {r['device']} | {r['bf16']} | {r['channels_last']} | {r['epoch_s']:.3f} "
                    f"| {r['rollout_forward_ms']:.2f} |"
                )
                results.setdefault("micro", []).append(r)

    plan: list[tuple[str, str, dict[str, Any]]] = []
    if args.quick:
        plan = [("2 local", "ours", {}), ("2 local", "SB3 defaults", SB3_DEFAULTS)]
    else:
        plan += [("2 local", name, opts) for name, opts in ABLATIONS]
        plan += [("2 local", "SB3 defaults", SB3_DEFAULTS)]
        for setting in ("1 local", "2 remote"):
            plan += [(setting, "ours", {}), (setting, "SB3 defaults", SB3_DEFAULTS)]
    # The same "ours" run with the learner on the GPU, right after the CPU one.
    gpu_plan: list[tuple[str, str, dict[str, Any]]] = [
        ("2 local", f"ours, learner on {d}", {"_device": d}) for d in devices[1:]
    ]
    print(f"\nEnd-to-end training (real MavNav-v0, arena {args.arena}):")
    print("| workers | configuration | env steps/s | learn (s) | load avg |\n|---|---|---|---|---|")
    for setting, name, opts in plan[:1] + gpu_plan + plan[1:]:
        opts = dict(opts)
        device = opts.pop("_device", "cpu")
        r = run_train(setting, opts, args.steps, args.arena, args.seed, device)
        r.update(config=name, load=load())
        results["runs"].append(r)
        print(f"| {setting} | {name} | {r['sps']:.1f} | {r['learn_s']:.1f} | {r['load']} |", flush=True)
    results["load_end"] = load()
    print(f"\n# load average at end {load()}; target >= 40 env steps/s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted: bench/train.py stopped before it finished", file=sys.stderr)
        sys.exit(130)
