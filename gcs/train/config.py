"""The training configuration: one dataclass is the config file format and the command line.

A config file (YAML or JSON) sets any field; ``gcs train`` has one flag per field
(:func:`shared.dataclass_cli.add_dataclass_args`), and a flag given overrides the file. Every field
has a one-line doc with its unit. Kept light (no torch import) so ``--help`` stays fast.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from shared.dataclass_cli import checked_fields
from shared.sim_env import ENV_ID

DEFAULT_ENV_ID = ENV_ID


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved beside every run and inside every checkpoint."""

    #: Gymnasium id of the simulator env (reached through the registry, never ``import sim``).
    env_id: str = DEFAULT_ENV_ID
    #: Extra env kwargs (arena, density, mode, max_steps, cap_m ...), passed to ``gymnasium.make``.
    env_kwargs: dict[str, Any] = field(default_factory=lambda: {"arena": "meta", "mode": "step"})
    #: Policy input: ``depth`` (the 1x128x128 view) or ``rgb`` (the paper's slow baseline).
    obs: Literal["depth", "rgb"] = "depth"
    #: Train on estimated depth: each worker turns the rendered frame into the pilot's view
    #: (camera JPEG -> depth backend -> view), e.g. ``{"depth": "student", "engine": "onnxruntime",
    #: "frame_size": [320, 240], "jpeg_quality": 85}`` (``gcs.train.estimated``); None = the
    #: simulator's own depth. Remote workers ship their camera frames and the trainer estimates.
    estimator: dict[str, Any] | None = None
    #: Environment steps to train for, counted over all workers.
    total_steps: int = 200_000
    #: Local simulator processes (spawn start method, one torch thread each).
    workers: int = 2
    #: Remote ``python -m sim worker`` envs to use instead of local ones (0 = local only).
    remote_workers: int = 0
    #: Pool name of the remote workers (``train/<pool>/...`` keys).
    pool: str = "default"
    #: Seconds a remote worker may take to answer one query before it counts as lost.
    worker_timeout_s: float = field(default=10.0, metadata={"aliases": ("--worker-timeout",)})
    #: Seconds to wait at start for enough remote workers to appear.
    discover_timeout_s: float = 60.0
    #: Base seed: env i is seeded ``seed + i``; torch, numpy and random are seeded with it.
    seed: int = 0
    #: Steps per env per rollout (PPO ``n_steps``); a rollout is ``n_steps * n_envs`` steps.
    n_steps: int = 256
    #: Minibatch size (samples); large minibatches amortise Python overhead on a CPU.
    batch_size: int = 256
    #: PPO epochs over each rollout.
    n_epochs: int = 4
    #: Adam learning rate at the start.
    learning_rate: float = 3e-4
    #: ``constant`` or ``linear`` (to 0 at ``total_steps``).
    lr_schedule: Literal["constant", "linear"] = "linear"
    #: Discount factor.
    gamma: float = 0.99
    #: GAE lambda.
    gae_lambda: float = 0.95
    #: PPO clip range.
    clip_range: float = 0.2
    #: Entropy bonus coefficient.
    ent_coef: float = 0.01
    #: Value loss coefficient.
    vf_coef: float = 0.5
    #: Gradient norm clip.
    max_grad_norm: float = 0.5
    #: Stop the epochs of one update early when the approximate KL passes 1.5x this (None = never).
    target_kl: float | None = 0.03
    #: Rewards are multiplied by this for learning; raw rewards are what gets logged.
    reward_scale: float = 0.01
    #: Run the conv/dense trunk under bf16 autocast (heads, logits and log-probs stay fp32).
    bf16: bool = True
    #: Keep conv activations channels-last (NHWC), faster with oneDNN.
    channels_last: bool = True
    #: Keep observations uint8 in the rollout buffer (False stores float32: 4x the memory).
    uint8_buffer: bool = True
    #: Torch threads of the trainer process while it collects (its rollout forward passes share
    #: the CPU with the simulator workers).
    torch_threads: int = 1
    #: Torch threads of the PPO update; 0 = every CPU of the machine. The workers wait for actions
    #: while the learner updates, so the update can use the cores they leave idle (on 2 cores one
    #: epoch over 512 samples takes 1.9 s on 2 threads against 3.2 s on 1).
    update_threads: int = 0
    #: How a rollout is collected from local workers: ``batched`` is SB3's (every env steps, then
    #: one forward pass for all); ``pipelined`` steps the envs in two halves and computes one
    #: half's next actions while the other half steps. On 2 cores the difference is within noise
    #: (``bench/train.py --collect-ab``, docs/results.md, session 13) and one seed gives other
    #: trajectories in the two: batched stays the default, so earlier runs reproduce; measure
    #: pipelined where the learner's share is larger. Remote workers and a single env always
    #: collect batched.
    collect: Literal["batched", "pipelined"] = "batched"
    #: Write a checkpoint every this many env steps (at the next rollout boundary).
    checkpoint_every: int = 20_000
    #: How many numbered checkpoints (``step_<N>.zip``) to keep, newest first; 0 keeps every one
    #: (for choosing a checkpoint on validation after the run).
    keep_checkpoints: int = 3
    #: Which layers train: ``all``, ``lastK`` (last K trunk layers + heads), ``heads``, or names.
    train_layers: str = "all"
    #: Weights to start from (an SB3 checkpoint .zip or a policy file); None = random init.
    init: str | None = field(default=None, metadata={"metavar": "PATH"})
    #: Experiment name used in the run name ``{env}__{exp}__{seed}__{time}``.
    exp_name: str = "dppo"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        # Unknown keys and values of the wrong type (``bf16: maybe``) are refused, never run with.
        cfg = cls(**checked_fields(cls, data, "training config"))
        cfg.validate()
        return cfg

    @classmethod
    def from_file(cls, path: str | Path) -> TrainConfig:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"training config not found: {p}")
        text = p.read_text()
        if p.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"{p}: a training config must be a mapping of keys to values")
        return cls.from_dict(data)

    def replace(self, **changes: Any) -> TrainConfig:
        cfg = dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})
        cfg.validate()
        return cfg

    @property
    def n_envs(self) -> int:
        return self.remote_workers if self.remote_workers > 0 else self.workers

    def validate(self) -> None:
        if self.obs not in ("depth", "rgb"):
            raise ValueError(f"obs must be 'depth' or 'rgb', got {self.obs!r}")
        if self.lr_schedule not in ("constant", "linear"):
            raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {self.lr_schedule!r}")
        if self.collect not in ("batched", "pipelined"):
            raise ValueError(f"collect must be 'batched' or 'pipelined', got {self.collect!r}")
        if self.n_envs < 1:
            raise ValueError("need at least one worker (--workers N or --remote-workers N)")
        if self.total_steps < 1 or self.n_steps < 1 or self.batch_size < 2 or self.n_epochs < 1:
            raise ValueError("total_steps, n_steps, n_epochs must be >= 1 and batch_size >= 2")
        if self.checkpoint_every < 1:
            raise ValueError("checkpoint_every must be >= 1 step")
        if self.keep_checkpoints < 0:
            raise ValueError("keep_checkpoints must be >= 0 (0 keeps every checkpoint)")
        if self.worker_timeout_s <= 0:
            raise ValueError("worker_timeout_s must be > 0")
        if self.torch_threads < 1 or self.update_threads < 0:
            raise ValueError("torch_threads must be >= 1 and update_threads >= 0 (0 = every CPU)")
        if self.estimator is not None:
            if self.obs != "depth":
                raise ValueError("estimator needs obs 'depth' (it makes the depth view from the render)")
            from gcs.train.estimated import check_estimator_spec

            check_estimator_spec(self.estimator)

    def env_make_kwargs(self) -> dict[str, Any]:
        """What ``gymnasium.make(env_id, ...)`` gets (the obs kind joins the config's env kwargs)."""
        return {**self.env_kwargs, "obs": self.obs}
