"""The training-side policy: SB3's ActorCriticPolicy on the paper's trunk, made fast on a CPU.

- ``bf16``: the trunk (convs and dense layers) runs under bf16 autocast; its 128-d features are
  cast back to fp32 before the heads, so logits, log-probabilities, values and the PPO ratio are
  fp32 (a 49-way softmax in bf16 would make ``exp(new - old)`` noisy).
- ``channels_last``: conv weights and inputs in NHWC, which oneDNN's conv kernels prefer.
- Layer freezing for transfer learning (``--train-layers``), and a float32 rollout buffer used
  only to measure what SB3's uint8 buffer buys.
"""

from __future__ import annotations

import functools
import logging
import re
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from gcs.policy.net import sb3_policy_kwargs

log = logging.getLogger(__name__)


class FastCnnPolicy(ActorCriticPolicy):
    """ActorCriticPolicy whose features extractor runs in bf16 / channels-last when asked."""

    def __init__(self, *args: Any, bf16: bool = False, channels_last: bool = False, **kwargs: Any) -> None:
        self.bf16 = bf16
        self.channels_last = channels_last
        super().__init__(*args, **kwargs)
        if channels_last:
            self.features_extractor.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(bf16=self.bf16, channels_last=self.channels_last)
        return data

    def extract_features(  # type: ignore[override]
        self, obs: torch.Tensor, features_extractor: nn.Module | None = None
    ) -> torch.Tensor:
        extractor = self.features_extractor if features_extractor is None else features_extractor
        if self.channels_last and obs.ndim == 4:
            obs = obs.contiguous(memory_format=torch.channels_last)
        if self.bf16 and _bf16_native(obs.device):
            dev = obs.device.type if obs.device.type in ("cpu", "cuda") else "cpu"
            with torch.autocast(device_type=dev, dtype=torch.bfloat16):
                f = super().extract_features(obs, extractor)  # type: ignore[arg-type]
            return f.float()  # type: ignore[union-attr]
        return super().extract_features(obs, extractor)  # type: ignore[arg-type,return-value]


@functools.cache
def _bf16_native(device: torch.device) -> bool:
    """bf16 autocast where the device does bf16 natively (``gcs.device.bf16_supported``: a GPU before
    Ampere or a CPU without AVX512-BF16/AMX does not: fp32 there, said once)."""
    from gcs.device import bf16_supported

    ok = bf16_supported(device)
    if not ok:
        log.warning("%s has no native bf16: the trunk runs in fp32 (config bf16=true ignored here)", device)
    return ok


class Float32RolloutBuffer(RolloutBuffer):
    """SB3's buffer storing observations as float32 (the 'uint8 buffer off' measurement only)."""

    def reset(self) -> None:
        super().reset()
        self.observations = np.zeros((self.buffer_size, self.n_envs, *self.obs_shape), dtype=np.float32)


def policy_kwargs(bf16: bool, channels_last: bool) -> dict[str, Any]:
    return {**sb3_policy_kwargs(), "bf16": bf16, "channels_last": channels_last}


def trunk_layers(policy: ActorCriticPolicy) -> list[tuple[str, nn.Module]]:
    """The trunk's parameterised layers in forward order (conv1..conv4, fc1..fc3), with names."""
    out: list[tuple[str, nn.Module]] = []
    for name, mod in policy.features_extractor.named_modules():
        if isinstance(mod, nn.Conv2d | nn.Linear):
            out.append((f"features_extractor.{name}", mod))
    return out


HEADS = ("action_net", "value_net")


def trainable_names(policy: ActorCriticPolicy, spec: str) -> list[str]:
    """Module names that train under ``spec``; everything else is frozen.

    ``all``: everything. ``heads``: only ``action_net`` and ``value_net``. ``lastK``: the last
    K trunk layers plus the heads (``last2`` = fc2, fc3, heads). Otherwise a comma list of module
    names (``features_extractor.trunk.fc.4,action_net``). An unknown name is an error, not a
    silently ignored option (PEDRA's transfer learning never took effect that way).
    """
    layers = trunk_layers(policy)
    spec = spec.strip()
    if spec == "all":
        return [n for n, _ in layers] + list(HEADS)
    if spec == "heads":
        return list(HEADS)
    m = re.fullmatch(r"last(\d+)", spec)
    if m:
        k = int(m.group(1))
        if not 0 <= k <= len(layers):
            raise ValueError(f"--train-layers {spec}: the trunk has {len(layers)} layers")
        return [n for n, _ in layers[len(layers) - k :]] + list(HEADS)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    known = dict(policy.named_modules())
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(
            f"--train-layers: unknown layers {bad}; trunk layers: {[n for n, _ in layers]} + {HEADS}"
        )
    return names


def apply_train_layers(policy: ActorCriticPolicy, spec: str) -> tuple[int, int]:
    """Freeze every parameter outside ``trainable_names``; returns (trainable, frozen) counts.

    Frozen parameters get ``requires_grad=False``: they receive no gradient, so Adam (which
    skips parameters without a gradient) and gradient clipping never touch them.
    """
    keep = trainable_names(policy, spec)
    trainable = frozen = 0
    for pname, p in policy.named_parameters():
        on = any(pname == k or pname.startswith(k + ".") for k in keep)
        p.requires_grad_(on)
        if on:
            trainable += p.numel()
        else:
            frozen += p.numel()
    log.info("train layers %r: %d parameters train, %d frozen", spec, trainable, frozen)
    return trainable, frozen
