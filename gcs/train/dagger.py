"""DAgger: distil the sim-truth policy (a privileged teacher) into a policy that flies on estimated depth.

The teacher (the shipped PPO policy) sees the simulator's true depth; the student policy sees
only what the pilot sees: the rendered frame through the camera JPEG and the student depth
network (:class:`gcs.train.estimated.EstimatedDepthEnv`). Each iteration:

1. *Collect* on the states the current student policy visits (DAgger, Ross et al. 2011; the
   privileged-teacher scheme of Loquercio et al. 2021): ``workers`` spawned processes fly
   ``steps_per_iter`` env steps in all; at each step the teacher labels the state with its action
   probabilities and value on the true-depth view, and the student policy's view is kept. With
   probability ``beta`` (``beta0`` in the first iteration, then ``beta0 * beta_decay**k``) the
   teacher's own action is flown instead of the student's, so early data stays near good paths.
2. *Aggregate* every iteration's samples.
3. *Fit* the student policy on all of them: cross-entropy to the teacher's probabilities (soft
   targets keep the teacher's second choices) plus ``value_coef`` x MSE to its value, so the
   value head stays usable for a PPO fine-tune. Optionally (``mirror``) every view is also
   seen flipped left-right with the mirrored target.

The student policy starts from the teacher's weights: the view keeps its shape and contract, so
the result is a drop-in ``.pt`` for ``gcs fly`` (its contract is the teacher's; ``meta`` says how
it was made). No reward is used. Output directory: ``config.json``, ``iterations.jsonl`` (one
line per iteration: data, rollout safe flight, fit loss and agreement), ``data_iter<k>.npz``
(that iteration's labelled samples: views, teacher probabilities and values), ``policy_iter<k>.pt``
and ``policy.pt`` (the last).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs.assets import shipped_policy
from shared.camera import STREAM_JPEG_QUALITY, jpeg_quality_problem
from shared.lifecycle import end_with_parent
from shared.sim_env import ENV_ID

log = logging.getLogger(__name__)

#: The shipped policy, as an absolute path: the run does not depend on the directory it starts in.
DEFAULT_TEACHER = str(shipped_policy())


@dataclass
class DaggerConfig:
    """Everything a DAgger run depends on; saved as the run's ``config.json``."""

    #: The privileged teacher: a policy file flown on the simulator's true depth.
    teacher: str = DEFAULT_TEACHER
    #: Weights the student policy starts from (default: the teacher's).
    init: str | None = None
    #: Gymnasium id of the simulator env (reached through the registry).
    env_id: str = ENV_ID
    #: Extra env kwargs: arena, randomisation, meta generator... (obs and mode are fixed: depth, step).
    env_kwargs: dict[str, Any] = field(
        default_factory=lambda: {
            "arena": "meta",
            "meta": {"corridor_p": 0.4},
            # Looks change every episode (what the depth network must not overfit); no per-frame
            # jitter, which would render the teacher's and the student's views from different poses.
            "randomisation": {
                "appearance": True,
                "lighting": True,
                "camera_pitch_std_deg": 2.0,
                "angle_noise_deg": 1.0,
            },
        }
    )
    #: Depth backend the student policy sees (a ``gcs.depth`` name) and its model file.
    depth: str = "student"
    depth_model: str | None = None
    #: How the student depth network runs in the workers (onnxruntime is faster on a busy CPU).
    depth_engine: str = "onnxruntime"
    #: Rendered frame (WxH) and its camera JPEG quality: the simulator's stream, what the pilot sees.
    frame_size: tuple[int, int] = (320, 240)
    jpeg_quality: int = STREAM_JPEG_QUALITY
    #: DAgger iterations (collect, aggregate, fit).
    iterations: int = 2
    #: Env steps collected per iteration, all workers together.
    steps_per_iter: int = 10000
    #: Collection processes (spawn, one torch thread each).
    workers: int = 2
    #: Chance that the teacher's action is flown in iteration 0, multiplied by ``beta_decay`` each iteration.
    beta0: float = 0.5
    beta_decay: float = 0.0
    #: Episode step limit while collecting (an episode also ends on collision).
    max_episode_steps: int = 500
    #: Epochs over the aggregated data per iteration, minibatch size, Adam learning rate.
    epochs: int = 3
    batch_size: int = 128
    learning_rate: float = 3e-4
    #: Weight of the value regression (teacher's value) beside the action cross-entropy.
    value_coef: float = 0.02
    #: Also fit every view flipped left-right with the mirrored target (left-right symmetry).
    mirror: bool = False
    #: Symmetric by construction: the student acts on the mean of its logits for the view and,
    #: mirrored back, for the view flipped left-right (saved as ``mirror_average``); it is fitted
    #: (and flies its rollouts) that way, so it learns to commit to a turn through the mean.
    equivariant: bool = False
    #: Temperature of the teacher's targets: 1 = its probabilities as they are, 0 = its argmax as a
    #: one-hot, between = sharpened (p ** (1/T), renormalised). The PPO teacher spreads its mass over
    #: neighbouring moves; soft targets left the fit's argmax agreement near 80 %.
    target_temperature: float = 1.0
    #: Labelled samples of earlier runs, pooled before the first fit: a run directory (its
    #: ``data_iter*.npz``) or ``.npz`` files, comma-separated.
    data: str | None = None
    #: Fit on ``data`` before the first collection, so iteration 1 already flies a fitted student;
    #: with ``iterations`` 0 the run is that fit alone.
    fit_first: bool = False
    #: Torch threads of the fitting process.
    torch_threads: int = 2
    #: Base seed: worker w of iteration k seeds its env with seed + 100000 k + w (clear of the
    #: validation seeds 1000-1039 of make select-checkpoint).
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["frame_size"] = list(self.frame_size)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DaggerConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown DAgger config keys {unknown}; known keys: {sorted(names)}")
        d = dict(data)
        if "frame_size" in d:
            d["frame_size"] = tuple(int(v) for v in d["frame_size"])
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.iterations < 0 or self.steps_per_iter < 1 or self.workers < 1:
            raise ValueError("iterations must be >= 0, steps_per_iter and workers >= 1")
        if self.iterations == 0 and not (self.fit_first and self.data):
            raise ValueError("iterations 0 means a fit on earlier data: give data and fit_first")
        if self.fit_first and not self.data:
            raise ValueError("fit_first needs data (a run directory or .npz files)")
        if not 0.0 <= self.target_temperature <= 10.0:
            raise ValueError(f"target_temperature must be in [0, 10], got {self.target_temperature}")
        if self.epochs < 1 or self.batch_size < 2 or self.learning_rate <= 0:
            raise ValueError("epochs must be >= 1, batch_size >= 2 and learning_rate > 0")
        if not 0.0 <= self.beta0 <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError("beta0 and beta_decay must be in [0, 1]")
        if problem := jpeg_quality_problem(self.jpeg_quality):
            raise ValueError(f"jpeg_quality: {problem}")
        if self.depth == "sim-truth":
            raise ValueError("the student policy must see an estimator, not sim-truth")
        if self.max_episode_steps < 1 or self.value_coef < 0:
            raise ValueError("max_episode_steps must be >= 1 and value_coef >= 0")

    def data_files(self) -> list[Path]:
        """The ``.npz`` files named by ``data``, in order; a missing one is an error."""
        files: list[Path] = []
        for part in (self.data or "").split(","):
            if not part.strip():
                continue
            p = Path(part.strip())
            if p.is_dir():
                found = sorted(p.glob("data_iter*.npz"), key=lambda f: int(f.stem.removeprefix("data_iter")))
                if not found:
                    raise FileNotFoundError(f"no data_iter*.npz in {p} (expected a gcs dagger run directory)")
                files += found
            elif p.is_file():
                files.append(p)
            else:
                raise FileNotFoundError(f"DAgger data not found: {p} (a run directory or an .npz file)")
        return files

    def beta(self, iteration: int) -> float:
        return float(self.beta0 * self.beta_decay**iteration) if iteration else float(self.beta0)


@dataclass
class Batch:
    """One worker's samples: student views, teacher labels, and the rollouts' safe flight."""

    views: np.ndarray  # (n, 128, 128) uint8
    probs: np.ndarray  # (n, 49) float32, the teacher's
    values: np.ndarray  # (n,) float32, the teacher's
    student_agrees: int  # steps where the student's argmax equalled the teacher's
    teacher_flown: int  # steps where the teacher's action was flown
    episodes: list[float]  # safe flight (m) of each finished episode
    collisions: int
    wall_s: float


#: Steps collected so far in this iteration, shared by the collection processes (set by _init_worker).
_progress: Any = None


def _init_worker(counter: Any, owner: int) -> None:
    global _progress
    _progress = counter
    end_with_parent(owner)  # a collection outlives an owner killed outright otherwise


def _state_bytes(state: dict[str, Any]) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in state.items()}, buf)
    return buf.getvalue()


def _collect(cfg: DaggerConfig, student_state: bytes, n_steps: int, beta: float, seed: int) -> Batch:
    """One collection process: fly ``n_steps`` with the student policy (teacher with chance ``beta``)."""
    import gymnasium as gym
    import torch

    from gcs.depth import make_backend
    from gcs.policy.files import env_policy_settings, load_policy
    from gcs.policy.net import DPPONet
    from gcs.train.estimated import EstimatedDepthEnv, PilotView

    torch.set_num_threads(1)
    t0 = time.monotonic()
    teacher = load_policy(cfg.teacher, expected_contract=None)
    student = DPPONet()
    student.load_state_dict(torch.load(io.BytesIO(student_state), map_location="cpu", weights_only=True))
    student.eval()
    opts: dict[str, Any] = {"engine": cfg.depth_engine} if cfg.depth == "student" else {}
    if cfg.depth == "student":
        opts["threads"] = 1
    depth = make_backend(cfg.depth, cfg.depth_model, **opts)
    base = gym.make(
        cfg.env_id,
        **{**cfg.env_kwargs, "obs": "depth", "mode": "step", "max_steps": cfg.max_episode_steps},
        seed=seed,
    )
    # The student sees the pilot's view in the contract the teacher's env view follows.
    env = EstimatedDepthEnv(
        base, PilotView(depth, cfg.frame_size, cfg.jpeg_quality, env_policy_settings(base).view)
    )
    rng = np.random.default_rng(seed)
    views = np.empty((n_steps, 128, 128), np.uint8)
    probs = np.empty((n_steps, 49), np.float32)
    values = np.empty(n_steps, np.float32)
    agree = flown = collisions = 0
    episodes: list[float] = []
    obs, info = env.reset(seed=seed)
    try:
        with torch.inference_mode():
            for i in range(n_steps):
                truth = torch.from_numpy(np.ascontiguousarray(info["truth_obs"]))
                t_logits, t_value = teacher.net(truth)
                s_logits = _student_logits(
                    student, torch.from_numpy(np.ascontiguousarray(obs)), cfg.equivariant
                )
                views[i] = obs[0]
                probs[i] = torch.softmax(t_logits[0], -1).numpy()
                values[i] = float(t_value[0])
                t_act, s_act = int(t_logits[0].argmax()), int(s_logits[0].argmax())
                agree += t_act == s_act
                use_teacher = rng.random() < beta
                flown += use_teacher
                obs, _, terminated, truncated, info = env.step(t_act if use_teacher else s_act)
                if _progress is not None and i % 100 == 99:
                    with _progress.get_lock():
                        _progress.value += 100
                if terminated or truncated:
                    collisions += bool(terminated)
                    episodes.append(float(info["safe_flight_m"]))
                    obs, info = env.reset()
    finally:
        env.close()
    return Batch(views, probs, values, agree, flown, episodes, collisions, time.monotonic() - t0)


def _student_logits(net: Any, x: Any, equivariant: bool) -> Any:
    """The student's logits for views ``x``; equivariant: through ``mirror_mean``, as ``gcs fly``
    acts on a ``mirror_average`` policy file."""
    from gcs.policy.files import mirror_mean

    if not equivariant:
        return net(x)[0]
    x = x if x.ndim == 4 else (x[None, None] if x.ndim == 2 else x[:, None])
    return mirror_mean(net, x)[0]


def sharpen(probs: np.ndarray, temperature: float) -> np.ndarray:
    """Targets at ``temperature`` (``DaggerConfig.target_temperature``): 0 is the argmax one-hot."""
    if temperature == 1.0:
        return probs
    if temperature == 0.0:
        out = np.zeros_like(probs)
        out[np.arange(len(probs)), probs.argmax(-1)] = 1.0
        return out
    logp = np.log(np.maximum(probs, 1e-12)) / temperature
    logp -= logp.max(-1, keepdims=True)
    e = np.exp(logp)
    return (e / e.sum(-1, keepdims=True)).astype(probs.dtype)


def _fit(
    net: Any, views: np.ndarray, probs: np.ndarray, values: np.ndarray, cfg: DaggerConfig, seed: int
) -> dict[str, float]:
    """Epochs of cross-entropy to the (sharpened) teacher targets (+ value MSE) over all the data.

    Returns the last epoch's means."""
    import torch
    from torch.nn import functional as F

    from gcs.policy.files import _mirror_index, mirror_mean

    torch.manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    net.train()
    n = len(views)
    mirror_idx = _mirror_index()
    probs = sharpen(probs, cfg.target_temperature)
    g = np.random.default_rng(seed)
    stats: dict[str, float] = {}
    t_start = last_report = time.monotonic()
    total = cfg.epochs * n
    for _epoch in range(cfg.epochs):
        order = g.permutation(n)
        tot = {"ce": 0.0, "value_mse": 0.0, "agree": 0.0, "n": 0.0}
        for s in range(0, n, cfg.batch_size):
            idx = np.sort(order[s : s + cfg.batch_size])
            x = torch.from_numpy(views[idx])[:, None]
            p = torch.from_numpy(probs[idx])
            v = torch.from_numpy(values[idx])
            if cfg.mirror:
                x = torch.cat([x, torch.flip(x, dims=[3])])
                p = torch.cat([p, p[:, mirror_idx]])
                v = torch.cat([v, v])
            logits, value = mirror_mean(net, x) if cfg.equivariant else net(x)
            ce = -(p * F.log_softmax(logits, -1)).sum(-1).mean()
            vl = F.mse_loss(value, v)
            loss = ce + cfg.value_coef * vl
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            b = len(x)
            tot["ce"] += float(ce.detach()) * b
            tot["value_mse"] += float(vl.detach()) * b
            tot["agree"] += float((logits.argmax(-1) == p.argmax(-1)).float().sum())
            tot["n"] += b
            now = time.monotonic()
            if now - last_report >= 60.0:  # a fit over many samples takes tens of minutes on a CPU
                last_report = now
                done = _epoch * n + s + len(idx)
                rate = done / (now - t_start)
                log.info(
                    "fit epoch %d/%d: %d/%d samples, %.0f samples/s, about %.1f min to go",
                    _epoch + 1,
                    cfg.epochs,
                    s + len(idx),
                    n,
                    rate,
                    (total - done) / max(rate, 1e-9) / 60,
                )
        stats = {k: tot[k] / tot["n"] for k in ("ce", "value_mse", "agree")}
        log.info(
            "fit epoch %d/%d on %d samples: cross-entropy %.3f, value mse %.3f, argmax agreement %.1f %%",
            _epoch + 1,
            cfg.epochs,
            n,
            stats["ce"],
            stats["value_mse"],
            100 * stats["agree"],
        )
    net.eval()
    return stats


def run_dagger(cfg: DaggerConfig, out: Path) -> Path:
    """The whole run (module docstring); returns the final policy file."""
    import torch

    from gcs.policy.files import load_policy, save_policy
    from gcs.policy.net import DPPONet

    cfg.validate()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
    torch.set_num_threads(cfg.torch_threads)
    teacher = load_policy(cfg.teacher, expected_contract=None)
    if teacher.mirror_average:
        raise ValueError(f"{cfg.teacher}: a mirror-averaged teacher is not supported (use its plain file)")
    init = load_policy(cfg.init, expected_contract=teacher.contract) if cfg.init else teacher
    net = DPPONet()
    net.load_state_dict(init.net.state_dict())
    net.eval()
    pools: dict[str, list[np.ndarray]] = {"views": [], "probs": [], "values": []}
    ctx = mp.get_context("spawn")  # never fork a pybullet or torch state
    log_path = out / "iterations.jsonl"
    t_run = time.monotonic()
    final = out / "policy.pt"
    per_worker = math.ceil(cfg.steps_per_iter / cfg.workers)

    def meta_for(iteration: int, samples: int) -> dict[str, Any]:
        return {
            "made_by": "gcs dagger",
            "teacher": str(cfg.teacher),
            "teacher_meta": teacher.meta,
            "iteration": iteration,
            "samples": samples,
            "depth": cfg.depth,
            "frame_size": list(cfg.frame_size),
            "jpeg_quality": cfg.jpeg_quality,
            "mirror": cfg.mirror,
            "equivariant": cfg.equivariant,
            "target_temperature": cfg.target_temperature,
            "data": cfg.data,
            "seed": cfg.seed,
        }

    for npz in cfg.data_files():
        with np.load(npz) as d:
            pools["views"].append(d["views"])
            pools["probs"].append(d["probs"])
            pools["values"].append(d["values"])
        log.info("pooled %d labelled samples from %s", len(pools["views"][-1]), npz)

    def fit_and_save(iteration: int, seed: int) -> tuple[Path, dict[str, Any]]:
        """Fit on every pooled sample, save ``policy_iter<iteration>.pt`` and the final policy;
        the path and the record's fit fields (samples, fit_s, fit_*)."""
        t1 = time.monotonic()
        views, probs, values = (np.concatenate(pools[key]) for key in ("views", "probs", "values"))
        fit = _fit(net, views, probs, values, cfg, seed)
        meta = meta_for(iteration, len(views))
        path = save_policy(
            out / f"policy_iter{iteration}.pt", net, teacher.contract, meta, mirror_average=cfg.equivariant
        )
        save_policy(final, net, teacher.contract, meta, mirror_average=cfg.equivariant)
        return path, {
            "samples": len(views),
            "fit_s": round(time.monotonic() - t1, 1),
            **{f"fit_{k2}": round(v2, 4) for k2, v2 in fit.items()},
        }

    def write_record(rec: dict[str, Any]) -> None:
        with log_path.open("a") as fh:
            fh.write(json.dumps(rec) + "\n")

    if cfg.fit_first:
        path, fitted = fit_and_save(0, cfg.seed)
        write_record({"iteration": 0, **fitted, "policy": path.name})
        log.info("fit on the pooled data: %s (%.0f s)", path, fitted["fit_s"])
    for k in range(cfg.iterations):
        beta = cfg.beta(k)
        t0 = time.monotonic()
        state = _state_bytes(net.state_dict())
        seeds = [cfg.seed + 100_000 * k + w for w in range(cfg.workers)]
        counter = ctx.Value("q", 0)
        with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(counter, os.getpid())) as pool:
            pending = pool.starmap_async(_collect, [(cfg, state, per_worker, beta, s) for s in seeds])
            while not pending.ready():
                pending.wait(30.0)
                done, dt = int(counter.value), time.monotonic() - t0
                if not pending.ready() and done:
                    log.info(
                        "iteration %d/%d: collecting, %d/%d steps, %.1f steps/s, about %.1f min to go",
                        k + 1,
                        cfg.iterations,
                        done,
                        per_worker * cfg.workers,
                        done / dt,
                        (per_worker * cfg.workers - done) / max(done / dt, 1e-9) / 60,
                    )
            batches = pending.get()
        t_collect = time.monotonic() - t0
        n_new = sum(len(b.views) for b in batches)
        for b in batches:
            pools["views"].append(b.views)
            pools["probs"].append(b.probs)
            pools["values"].append(b.values)
        # Kept on disk (about 16 KB a sample), so a later fit can reuse the labelled states.
        np.savez(
            out / f"data_iter{k + 1}.npz",
            views=np.concatenate([b.views for b in batches]),
            probs=np.concatenate([b.probs for b in batches]),
            values=np.concatenate([b.values for b in batches]),
        )
        eps = [e for b in batches for e in b.episodes]
        collisions = sum(b.collisions for b in batches)
        agree = sum(b.student_agrees for b in batches) / max(n_new, 1)
        log.info(
            "iteration %d/%d: collected %d steps in %.0f s (%.0f steps/s), beta %.2f, %d episodes, "
            "%d collisions, mean safe flight %.1f m, student agrees with teacher on %.1f %% of steps",
            k + 1,
            cfg.iterations,
            n_new,
            t_collect,
            n_new / max(t_collect, 1e-9),
            beta,
            len(eps),
            collisions,
            float(np.mean(eps)) if eps else float("nan"),
            100 * agree,
        )
        path, fitted = fit_and_save(k + 1, cfg.seed + k)
        write_record(
            {
                "iteration": k + 1,
                "beta": beta,
                "new_steps": n_new,
                "collect_s": round(t_collect, 1),
                "collect_steps_per_s": round(n_new / max(t_collect, 1e-9), 1),
                "episodes": len(eps),
                "collisions": collisions,
                "rollout_mean_safe_flight_m": round(float(np.mean(eps)), 2) if eps else None,
                "rollout_student_agreement": round(agree, 4),
                "teacher_flown": sum(b.teacher_flown for b in batches),
                **fitted,
                "policy": path.name,
            }
        )
        elapsed = time.monotonic() - t_run
        log.info(
            "iteration %d/%d done: %s (fit %.0f s); %.1f min elapsed, about %.1f min to go",
            k + 1,
            cfg.iterations,
            path,
            fitted["fit_s"],
            elapsed / 60,
            elapsed / (k + 1) * (cfg.iterations - k - 1) / 60,
        )
    return final
