"""TensorBoard under stable names, the episode CSV, the progress bar, and checkpoint timing.

Scalar names (stable: plots and docs depend on them):

- ``charts/episodic_return`` (raw), ``charts/episodic_return_scaled`` (what PPO learned from),
  ``charts/episodic_length`` (steps), ``charts/safe_flight_m`` (per-episode MSF, m),
  ``charts/progress`` (farthest reach from the start, m), ``charts/area_m2``, ``charts/collided``,
  all against the global env step;
- ``charts/SPS`` (env steps per second over the last rollout+update), ``charts/learning_rate``;
- ``losses/value_loss``, ``losses/policy_loss``, ``losses/entropy``, ``losses/approx_kl``,
  ``losses/clipfrac``, ``losses/explained_variance``, ``losses/loss``, ``losses/n_updates``
  (SB3's ``train/*`` renamed); SB3's ``rollout/*`` and ``time/*`` pass through.

``episodes.csv`` in the run directory has one row per episode (for the return-vs-episode plot).
"""

from __future__ import annotations

import csv
import logging
import numbers
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from gcs.train.wrappers import EpisodeRecord, ScaledRewardMonitor

log = logging.getLogger(__name__)

_RENAME = {
    "train/value_loss": "losses/value_loss",
    "train/policy_gradient_loss": "losses/policy_loss",
    "train/entropy_loss": "losses/entropy",
    "train/approx_kl": "losses/approx_kl",
    "train/clip_fraction": "losses/clipfrac",
    "train/explained_variance": "losses/explained_variance",
    "train/loss": "losses/loss",
    "train/n_updates": "losses/n_updates",
    "train/clip_range": "losses/clip_range",
    "train/learning_rate": "charts/learning_rate",
    "train/std": "losses/std",
}

EPISODE_FIELDS = list(EpisodeRecord.__dataclass_fields__)


class RenamedTensorBoard(KVWriter):
    """SB3 logger output that writes scalars to our SummaryWriter under the stable names."""

    def __init__(self, writer: SummaryWriter) -> None:
        self.writer = writer

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        for key, value in key_values.items():
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                continue
            self.writer.add_scalar(_RENAME.get(key, key), float(value), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.flush()


def make_logger(writer: SummaryWriter, folder: Path) -> Logger:
    return Logger(folder=str(folder), output_formats=[RenamedTensorBoard(writer)])


def quiet_logger() -> Logger:
    """A logger that writes nothing. Without one, each ``learn()`` of a model with ``verbose=0``
    and no tensorboard folder makes SB3 configure its default, which creates an empty
    ``/tmp/SB3-<time>`` folder (a hundred were left by tests and benchmarks)."""
    return Logger(folder=None, output_formats=[])


def hparams_markdown(params: dict[str, Any]) -> str:
    rows = "\n".join(f"|{k}|{v}|" for k, v in sorted(params.items()))
    return f"|param|value|\n|-|-|\n{rows}"


class TrainCallback(BaseCallback):
    """Per step: progress bar and episode logging. Per rollout: SPS and checkpoints."""

    def __init__(
        self,
        writer: SummaryWriter,
        monitor: ScaledRewardMonitor,
        episodes_csv: Path,
        total_steps: int,
        checkpoint_every: int,
        save: Callable[[], None],
        progress: bool = True,
    ) -> None:
        super().__init__()
        self.writer = writer
        self.monitor = monitor
        self.total_steps = total_steps
        self.checkpoint_every = checkpoint_every
        self.save = save
        self.progress = progress
        self.bar: tqdm[Any] | None = None
        self.csv_path = episodes_csv
        self._csv_file: Any = None
        self._csv: Any = None
        self._t_rollout = time.monotonic()
        self._steps_rollout = 0
        self.last_saved = 0
        self.episodes: list[EpisodeRecord] = []

    def _on_training_start(self) -> None:
        new = not self.csv_path.exists()
        self._csv_file = open(self.csv_path, "a", newline="")  # noqa: SIM115 - closed in _on_training_end
        self._csv = csv.DictWriter(self._csv_file, fieldnames=EPISODE_FIELDS)
        if new:
            self._csv.writeheader()
        start = int(self.model.num_timesteps)
        self.last_saved = start
        self._steps_rollout = start
        if self.progress:
            # Into a log file (nohup), a redraw every 30 s instead of ten a second.
            every = 0.5 if sys.stderr.isatty() else 30.0
            self.bar = tqdm(
                total=self.total_steps,
                initial=start,
                unit="step",
                dynamic_ncols=True,
                smoothing=0.05,
                mininterval=every,
            )

    def _on_rollout_start(self) -> None:
        # SB3 calls this after train(): the boundary where a checkpoint is consistent.
        steps = int(self.model.num_timesteps)
        # Write this update's losses now, at the step they belong to (SB3 itself would write them
        # one rollout later, and never the last update's).
        self.model.logger.dump(step=steps)
        now = time.monotonic()
        if steps > self._steps_rollout:
            sps = (steps - self._steps_rollout) / max(now - self._t_rollout, 1e-9)
            self.writer.add_scalar("charts/SPS", sps, steps)
        self._t_rollout, self._steps_rollout = now, steps
        if steps - self.last_saved >= self.checkpoint_every:
            self.save()
            self.last_saved = steps

    def _on_step(self) -> bool:
        n = int(self.model.n_envs)
        if self.bar is not None:
            self.bar.update(n)
        for ep in self.monitor.drain():
            self.episodes.append(ep)
            s = ep.step
            self.writer.add_scalar("charts/episodic_return", ep.return_raw, s)
            self.writer.add_scalar("charts/episodic_return_scaled", ep.return_scaled, s)
            self.writer.add_scalar("charts/episodic_length", ep.length, s)
            self.writer.add_scalar("charts/safe_flight_m", ep.safe_flight_m, s)
            self.writer.add_scalar("charts/progress", ep.progress_m, s)
            self.writer.add_scalar("charts/area_m2", ep.area_m2, s)
            self.writer.add_scalar("charts/collided", float(ep.collided), s)
            self._csv.writerow(ep.to_dict())
            if self.bar is not None:
                # No refresh here: the bar redraws at its own interval (a log file stays small).
                self.bar.set_postfix(
                    ep=ep.episode, ret=f"{ep.return_raw:.0f}", msf=f"{ep.safe_flight_m:.1f}m", refresh=False
                )
        if self._csv_file is not None:
            self._csv_file.flush()
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self._csv_file is not None:
            self._csv_file.close()
        self.writer.flush()
