"""The training run, top to bottom: config -> seeding -> envs -> PPO -> learn -> checkpoints.

``train(cfg, out, resume=...)`` is what ``python -m gcs train`` calls; tests and the benchmark
call it too. The run directory holds ``config.json``, ``run.json`` (git commit, host, torch),
``tb/`` (TensorBoard events), ``episodes.csv``, ``checkpoints/`` and, at the end,
``policy.pt`` (a policy file with its contract, for ``gcs fly`` and ``gcs eval``).

The learner (rollout forward passes and the PPO update) runs on ``device`` (``--device``; a
CUDA GPU when there is one); the simulator workers stay CPU processes. The device is a property
of the machine, not of the run: it is not in the config, so a run started on a GPU resumes on a
CPU (checkpoints are loaded with ``map_location`` set to this machine's device) and the other way round.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import random
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env.base_vec_env import VecEnv
from torch.utils.tensorboard import SummaryWriter

from gcs.policy.files import contract_from_settings, export_sb3, load_policy
from gcs.provenance import git_commit
from gcs.train.checkpoint import latest_checkpoint, save_checkpoint
from gcs.train.config import TrainConfig
from gcs.train.envs import SplitSubprocVecEnv, make_local_vec_env, probe_env
from gcs.train.policy import FastCnnPolicy, Float32RolloutBuffer, apply_train_layers, policy_kwargs
from gcs.train.remote import WorkerLostError, ZenohVecEnv
from gcs.train.tblog import TrainCallback, hparams_markdown, make_logger, quiet_logger
from gcs.train.wrappers import ScaledRewardMonitor
from shared.policy_settings import PolicySettings
from shared.transport import ZenohOptions

log = logging.getLogger(__name__)


class TrainError(RuntimeError):
    """A run that cannot start or continue (bad resume, missing init weights, lost workers)."""


@dataclass
class TrainResult:
    out: Path
    steps: int
    episodes: int
    wall_s: float
    sps: float
    checkpoint: Path | None
    policy: Path | None
    #: Seconds of ``wall_s`` spent collecting rollouts and in the PPO update (the rest: start-up,
    #: checkpoints, callbacks).
    collect_s: float = 0.0
    update_s: float = 0.0


class EnvConfigError(TrainError):
    """The env refused the run's settings (an unknown arena, a bad kwarg), found before any work."""


def remote_settings(venv: Any, cfg: TrainConfig) -> PolicySettings:
    """The policy settings remote workers report for their env (``sim worker``'s info reply)."""
    raw = getattr(venv, "remote_info", {}).get("policy_settings")
    if raw is None:
        # A worker of an older build: the contract can only come from this config's kwargs.
        log.warning("remote workers report no policy settings: the contract is made from this config")
        try:
            return probe_env(cfg.env_id, cfg.env_make_kwargs())
        except ValueError as e:
            raise EnvConfigError(str(e)) from None
    try:
        return PolicySettings.from_dict(raw)
    except ValueError as e:
        raise TrainError(f"remote workers sent bad policy settings: {e}") from None


def seed_everything(seed: int) -> None:
    # ---- seeding: python, numpy, torch (env seeds: seed + worker index, at the first reset) ----
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_vec_env(
    cfg: TrainConfig, zenoh_opts: ZenohOptions | None, in_process: bool = False
) -> tuple[VecEnv, Any]:
    """The workers as one VecEnv: remote (a Zenoh session is returned too, to close) or local."""
    if cfg.remote_workers > 0:
        from shared.transport import open_session

        frames, to_view = None, None
        if cfg.estimator is not None:
            # The workers ship camera frames; the estimator runs here, on the trainer's side.
            from gcs.train.estimated import remote_estimator

            frames, to_view = remote_estimator(cfg.estimator)
        session = open_session(zenoh_opts or ZenohOptions())
        try:
            venv = ZenohVecEnv(
                session,
                cfg.pool,
                cfg.remote_workers,
                timeout_s=cfg.worker_timeout_s,
                discover_timeout_s=cfg.discover_timeout_s,
                frames=frames,
                to_view=to_view,
            )
            if to_view is not None:
                to_view.use_view(remote_settings(venv, cfg).view)
        except Exception:
            session.close()
            raise
        theirs = venv.remote_info.get("env_kwargs")
        if theirs != cfg.env_make_kwargs():
            # Workers are started with their own flags: say so when they differ from this config.
            log.warning(
                "remote workers run env kwargs %s; this config says %s", theirs, cfg.env_make_kwargs()
            )
        return venv, session
    venv = make_local_vec_env(
        cfg.env_id, cfg.env_make_kwargs(), cfg.workers, in_process=in_process, estimator=cfg.estimator
    )
    return venv, None


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor in it (nested dicts, lists, tuples) detached and copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


class LearnerPPO(PPO):
    """SB3's PPO whose saved checkpoints hold CPU tensors, wherever the learner runs, and whose
    update uses the CPU cores the waiting workers leave idle.

    SB3 saves the policy's and Adam's state dicts as they are, on the learner's device; a
    checkpoint of a GPU run would then need ``map_location`` in every reader. Mapping them to the
    CPU at save time makes the file the same whatever device wrote it (readers still map
    explicitly: :func:`load_checkpoint`, :func:`gcs.policy.files.load_policy`).

    Collection and update alternate: while :meth:`train` runs, every worker waits for its next
    action, so a CPU learner updates on ``update_threads`` torch threads (0 = every CPU) and goes
    back to its collection thread count after. The seconds spent in each phase are kept in
    ``phase_s`` and logged as ``time/collect_s`` and ``time/update_s`` for each rollout (and the
    update's thread count as ``time/update_threads``).
    """

    #: Torch threads during the update (0 = every CPU); :func:`train` sets it from the config.
    update_threads: int = 0
    #: Pipeline the rollout's forward passes with the workers' steps where the env allows it
    #: (:meth:`_collect_pipelined`); :func:`train` sets it from the config's ``collect``.
    pipeline: bool = False

    def _excluded_save_params(self) -> list[str]:
        # Timing belongs to this process's run, not to the checkpoint a resume continues.
        return [*super()._excluded_save_params(), "phase_s"]

    def _phase(self, name: str, seconds: float) -> None:
        phase: dict[str, float] = self.__dict__.setdefault("phase_s", {"collect": 0.0, "update": 0.0})
        phase[name] += seconds
        self.logger.record(f"time/{name}_s", seconds)

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        t0 = time.perf_counter()
        try:
            split = _split_env(env) if self.pipeline else None
            if split is not None:
                return self._collect_pipelined(env, split, callback, rollout_buffer, n_rollout_steps)
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        finally:
            self._phase("collect", time.perf_counter() - t0)

    def _collect_pipelined(
        self,
        env: VecEnv,
        split: SplitSubprocVecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """SB3's ``collect_rollouts`` with the envs stepped in two halves, one step apart in time.

        Batched, every worker waits while the learner runs the forward pass of all envs and
        stores the step, and the learner waits while the workers step: on a 2-core machine a
        core sits idle either way. Here the first half's next actions are computed and sent as
        soon as its step is back, while the second half is still stepping, and the buffer and
        callbacks run while both halves step. What is stored is what SB3 stores (each env's
        observation, action, value and log-probability from the same policy, the same
        bootstrapping of time limits), in the same order; only the action draws come in two
        calls per step instead of one, so a seed gives other (equally valid) trajectories than
        ``collect="batched"``. On 2 cores it is no faster within noise (docs/results.md, session
        13): each worker the learner wakes takes the learner's core, so little is hidden.
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        callback.on_rollout_start()
        n = env.num_envs
        halves = (np.arange(n // 2), np.arange(n // 2, n))
        actions = np.zeros(n, dtype=np.int64)
        values = torch.zeros((n, 1), device=self.device)
        log_probs = torch.zeros(n, device=self.device)

        def act(h: int, obs: np.ndarray) -> None:
            idx = halves[h]
            with torch.no_grad():
                a, v, lp = self.policy(obs_as_tensor(obs[idx], self.device))
            actions[idx] = a.cpu().numpy().reshape(-1)
            values[idx] = v.reshape(-1, 1)
            log_probs[idx] = lp.reshape(-1)
            split.step_async_envs(idx, actions[idx])

        obs = np.asarray(self._last_obs)
        for h in (0, 1):
            act(h, obs)
        n_steps = 0
        new_obs = obs
        dones = np.zeros(n, dtype=bool)
        while n_steps < n_rollout_steps:
            step_actions, step_values, step_log_probs = actions.copy(), values.clone(), log_probs.clone()
            last = n_steps + 1 == n_rollout_steps
            new_obs = np.empty_like(obs)
            rewards = np.zeros(n, dtype=np.float32)
            dones = np.zeros(n, dtype=bool)
            infos: list[dict[str, Any]] = [{} for _ in range(n)]
            for h in (0, 1):
                idx = halves[h]
                o, r, d, inf = split.step_wait_envs(idx)
                new_obs[idx], rewards[idx], dones[idx] = o, r, d
                for j, info in zip(idx, inf, strict=True):
                    infos[int(j)] = info
                if not last:
                    # The next step of this half starts now, while the other half still steps.
                    act(h, new_obs)
            new_obs, rewards, dones, infos = env.account(new_obs, rewards, dones, infos)  # type: ignore[attr-defined]
            self.num_timesteps += n
            callback.update_locals(locals())
            if not callback.on_step():
                split.drain()  # an early stop leaves the next steps in flight
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            for i, done in enumerate(dones):
                if (
                    done
                    and infos[i].get("terminal_observation") is not None
                    and infos[i].get("TimeLimit.truncated", False)
                ):
                    terminal_obs = self.policy.obs_to_tensor(infos[i]["terminal_observation"])[0]
                    with torch.no_grad():
                        terminal_value = self.policy.predict_values(terminal_obs)[0]
                    rewards[i] += self.gamma * terminal_value
            rollout_buffer.add(
                obs,
                step_actions.reshape(-1, 1),
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                step_values,
                step_log_probs,
            )
            obs = new_obs
            self._last_obs = new_obs
            self._last_episode_starts = dones
        with torch.no_grad():
            last_values = self.policy.predict_values(obs_as_tensor(new_obs, self.device))
        rollout_buffer.compute_returns_and_advantage(last_values=last_values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def train(self) -> None:
        on_cpu = self.device.type == "cpu"
        before = torch.get_num_threads()
        if on_cpu:
            torch.set_num_threads(self.update_threads or os.cpu_count() or 1)
            self.logger.record("time/update_threads", torch.get_num_threads())
        t0 = time.perf_counter()
        try:
            super().train()
        finally:
            if on_cpu:
                torch.set_num_threads(before)
            self._phase("update", time.perf_counter() - t0)

    def get_parameters(self) -> dict[str, dict[str, Any]]:
        return {name: to_cpu(sd) for name, sd in super().get_parameters().items()}


def _split_env(env: VecEnv) -> SplitSubprocVecEnv | None:
    """The SplitSubprocVecEnv right under the trainer's monitor, when it can be stepped in halves."""
    inner = getattr(env, "venv", None)
    if (
        isinstance(env, ScaledRewardMonitor)
        and isinstance(inner, SplitSubprocVecEnv)
        and env.num_envs >= 2
        and isinstance(env.action_space, gym.spaces.Discrete)
        and isinstance(env.observation_space, gym.spaces.Box)
    ):
        return inner
    return None


def load_checkpoint(path: Path, env: VecEnv, device: torch.device | str) -> PPO:
    """A training checkpoint, its tensors mapped to ``device`` (any device may have written it)."""
    # Loading with the env rebuilds the rollout buffer for this many workers and drops the
    # stale last observation (the envs are reset at the start of learn()). SB3 passes ``device``
    # to torch.load as map_location.
    model = LearnerPPO.load(path, env=env, device=device, force_reset=True)
    model.set_logger(quiet_logger())
    return model


def _lr(cfg: TrainConfig) -> Any:
    if cfg.lr_schedule == "linear":
        lr0 = cfg.learning_rate

        def schedule(progress_remaining: float) -> float:
            return lr0 * progress_remaining

        return schedule
    return cfg.learning_rate


def build_model(
    cfg: TrainConfig, venv: VecEnv, writer_dir: Path | None = None, device: torch.device | str = "cpu"
) -> PPO:
    buffer_cls: type[RolloutBuffer] = RolloutBuffer if cfg.uint8_buffer else Float32RolloutBuffer
    model = LearnerPPO(
        FastCnnPolicy,
        venv,
        learning_rate=_lr(cfg),
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        target_kl=cfg.target_kl,
        rollout_buffer_class=buffer_cls,
        policy_kwargs=policy_kwargs(cfg.bf16, cfg.channels_last),
        seed=cfg.seed,
        device=device,
        verbose=0,
    )
    model.set_logger(quiet_logger())  # train() sets its TensorBoard one
    return model


def _stop_local_workers(venv: Any) -> None:
    """End a SubprocVecEnv's worker processes at once, after an interrupt (Ctrl-C, SIGTERM).

    The interrupt can land inside ``step_wait()`` between two workers' replies. SB3's ``close()``
    would then wait for a reply from a worker that has already given it, for ever (seen in CI).
    The workers hold nothing a checkpoint needs, so they are terminated and the env marked closed.
    Remote workers (Zenoh) have no processes here and close as usual.
    """
    procs = getattr(venv, "processes", None)
    if not procs:
        return
    for p in procs:
        p.terminate()
    for p in procs:
        p.join(5)
    venv.closed = True


def load_init_weights(model: PPO, path: str) -> None:
    """Start from another run's weights (policy file or SB3 zip): trunk and heads, strictly."""
    p = Path(path)
    if not p.is_file():
        raise TrainError(f"--init {p}: no such file (a policy .pt or an SB3 checkpoint .zip)")
    pol = load_policy(p, expected_contract=None)  # read on the CPU; load_state_dict copies to the device
    sd = {
        "features_extractor.trunk." + k[len("trunk.") :] if k.startswith("trunk.") else k: v
        for k, v in pol.net.state_dict().items()
    }
    own = model.policy.state_dict()
    missing = [
        k for k in own if k.startswith(("features_extractor.", "action_net.", "value_net.")) and k not in sd
    ]
    bad = [k for k, v in sd.items() if k in own and own[k].shape != v.shape]
    if missing or bad:
        raise TrainError(f"--init {p}: weights do not fit (missing {missing[:3]}, shape mismatch {bad[:3]})")
    model.policy.load_state_dict({**own, **{k: v for k, v in sd.items() if k in own}}, strict=True)
    log.info("initial weights from %s", p)


def _trim_episodes(path: Path, max_step: int) -> None:
    """Drop episode rows logged after the checkpoint being resumed (a kill -9 leaves some)."""
    if not path.is_file():
        return
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        w.writerows(r for r in rows if int(r["step"]) <= max_step)
    tmp.replace(path)


def train(
    cfg: TrainConfig,
    out: Path,
    *,
    resume: bool = False,
    zenoh_opts: ZenohOptions | None = None,
    progress: bool = True,
    in_process: bool = False,
    device: torch.device | str = "cpu",
) -> TrainResult:
    """Train (or resume) a run in ``out``; returns what was done. Raises TrainError / WorkerLostError.

    ``device``: where the learner runs (a resolved device, :func:`gcs.device.resolve_device`).
    """
    device = torch.device(device)
    out = Path(out)
    torch.set_num_threads(cfg.torch_threads)
    ckpt = latest_checkpoint(out) if resume else None
    if resume and ckpt is None:
        raise TrainError(f"--resume: no checkpoint in {out / 'checkpoints'} (train without --resume first)")
    if resume:
        saved = json.loads((out / "config.json").read_text()) if (out / "config.json").is_file() else None
        if saved is not None:
            # Schedules and freezing must match the run being continued; a bigger budget is allowed.
            base = TrainConfig.from_dict(saved)
            cfg = base.replace(
                total_steps=cfg.total_steps,
                workers=cfg.workers,
                remote_workers=cfg.remote_workers,
                pool=cfg.pool,
                checkpoint_every=cfg.checkpoint_every,
                keep_checkpoints=cfg.keep_checkpoints,
            )
    settings: PolicySettings | None = None
    if cfg.remote_workers == 0:
        try:
            settings = probe_env(cfg.env_id, cfg.env_make_kwargs())
        except ValueError as e:
            raise EnvConfigError(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    seed_everything(cfg.seed)
    git = git_commit()
    venv, session = make_vec_env(cfg, zenoh_opts, in_process=in_process)
    try:
        # Stamped from what the env instance uses (its step, period, input), never from defaults.
        contract = contract_from_settings(settings if settings is not None else remote_settings(venv, cfg))
        monitor = ScaledRewardMonitor(venv, cfg.reward_scale)
        if ckpt is not None:
            model = load_checkpoint(ckpt, monitor, device)
            meta_prev = getattr(model, "mavnav_train", {}) or {}
            monitor.steps = int(model.num_timesteps)
            monitor.episodes = int(meta_prev.get("episodes", 0))
            # New episodes after a resume, not a replay of the first ones.
            monitor.seed(cfg.seed + int(model.num_timesteps))
            _trim_episodes(out / "episodes.csv", int(model.num_timesteps))
            log.info("resuming %s at step %d (episode %d)", ckpt, model.num_timesteps, monitor.episodes)
        else:
            model = build_model(cfg, monitor, device=device)
            if cfg.init:
                load_init_weights(model, cfg.init)
        apply_train_layers(model.policy, cfg.train_layers)
        if isinstance(model, LearnerPPO):
            model.update_threads = cfg.update_threads
            model.pipeline = cfg.collect == "pipelined"
        steps0 = int(model.num_timesteps)

        writer = SummaryWriter(log_dir=str(out / "tb"), purge_step=steps0 + 1 if steps0 > 0 else None)
        model.set_logger(make_logger(writer, out / "tb"))
        run_info = {
            **git,
            "host": socket.gethostname(),
            "platform": platform.platform(),
            "torch": torch.__version__,
            "device": str(model.device),
            "n_envs": cfg.n_envs,
            "started_at_step": steps0,
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
        with open(out / "runs.jsonl", "a") as f:
            f.write(json.dumps(run_info) + "\n")
        writer.add_text("hyperparameters", hparams_markdown({**cfg.to_dict(), **run_info}), steps0)

        def meta() -> dict[str, Any]:
            return {
                "config": cfg.to_dict(),
                "episodes": monitor.episodes,
                "contract": contract,
                "git": git,
                "summary": {"episodes": monitor.episodes, "git_commit": git["commit"], "obs": cfg.obs},
            }

        def save() -> None:
            save_checkpoint(model, out, contract, meta(), keep=cfg.keep_checkpoints)

        cb = TrainCallback(
            writer,
            monitor,
            out / "episodes.csv",
            cfg.total_steps,
            cfg.checkpoint_every,
            save,
            progress=progress,
        )
        t0 = time.monotonic()
        remaining = cfg.total_steps - steps0
        last: Path | None = latest_checkpoint(out)
        if remaining > 0:
            try:
                # Not resetting the counter keeps the step count, lr schedule and clip schedule running
                # from where the checkpoint stopped (SB3 adds num_timesteps to the budget).
                model.learn(
                    total_timesteps=remaining,
                    callback=cb,
                    reset_num_timesteps=steps0 == 0,
                    progress_bar=False,
                )
            except (WorkerLostError, EOFError, BrokenPipeError, ConnectionError) as e:
                writer.flush()
                at = latest_checkpoint(out)
                raise WorkerLostError(
                    f"{e}\ntraining stopped at step {model.num_timesteps}; last checkpoint: "
                    f"{at or 'none yet'} (continue with --resume --out {out})"
                ) from e
            model.logger.dump(step=int(model.num_timesteps))  # the last update's losses
            save()
            last = latest_checkpoint(out)
        wall = time.monotonic() - t0
        done = int(model.num_timesteps) - steps0
        sps = done / wall if wall > 0 else 0.0
        writer.flush()
        writer.close()
        policy_path: Path | None = None
        if last is not None and cfg.obs == "rgb":
            # DPPONet (the flying network) takes the 1-channel depth view: an RGB policy stays a checkpoint.
            log.info(
                "obs=rgb: no policy.pt export (gcs fly and gcs eval fly depth policies); checkpoint %s", last
            )
        elif last is not None:
            policy_path = export_sb3(
                model,
                out / "policy.pt",
                contract,
                {
                    "steps": int(model.num_timesteps),
                    "episodes": monitor.episodes,
                    "git_commit": git["commit"],
                    "obs": cfg.obs,
                },
            )
        phase = getattr(model, "phase_s", {})
        return TrainResult(
            out,
            int(model.num_timesteps),
            monitor.episodes,
            wall,
            sps,
            last,
            policy_path,
            collect_s=phase.get("collect", 0.0),
            update_s=phase.get("update", 0.0),
        )
    except KeyboardInterrupt:
        _stop_local_workers(venv)
        raise
    finally:
        venv.close()
        if session is not None:
            session.close()
