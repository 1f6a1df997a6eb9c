"""The D-PPO policy network: the paper's CNN on the 1 x 128 x 128 depth view, 49 action logits.

Layers (input ``(B, 1, 128, 128)`` uint8 0..255, scaled by 1/255 inside the network)::

    conv1  96 filters 7x7, stride 4, padding 0, ReLU   -> 96 x 31 x 31
    pool1  max 3x3, stride 2, padding 0                -> 96 x 15 x 15
    conv2  64 filters 5x5, stride 1, padding 2, ReLU   -> 64 x 15 x 15
    pool2  max 3x3, stride 2, padding 0                -> 64 x  7 x  7
    conv3  64 filters 3x3, stride 1, padding 1, ReLU   -> 64 x  7 x  7
    conv4  64 filters 3x3, stride 1, padding 1, ReLU   -> 64 x  7 x  7
    pool3  max 3x3, stride 2, padding 0                -> 64 x  3 x  3  (flatten: 576)
    fc1    1024, ReLU; fc2 256, ReLU; fc3 128, ReLU    -> the 128-d features
    heads  action_net 128 -> 49 logits (softmax over the 7x7 grid), value_net 128 -> 1

Stride 4 on conv1 (PEDRA's C3F2 lineage) is what makes the network train and fly on a CPU. The
flatten size is found by a dry forward pass, so another view size still builds. About 1.13 M
parameters (:func:`param_count`).

Two front doors share one trunk (:class:`DPPOTrunk`) and therefore one set of weight names:

- :class:`DPPOExtractor`, a stable-baselines3 ``BaseFeaturesExtractor`` for training. Use
  :func:`sb3_policy_kwargs` verbatim::

      PPO("CnnPolicy", env, policy_kwargs=sb3_policy_kwargs(), ...)
      # == dict(features_extractor_class=DPPOExtractor, features_extractor_kwargs={},
      #         net_arch=[], normalize_images=False, share_features_extractor=True)

  ``net_arch=[]`` makes SB3's ``action_net`` (Linear 128 -> 49) and ``value_net`` (Linear 128 -> 1)
  sit directly on the 128-d features, exactly the heads of :class:`DPPONet`, so an SB3 model
  exports to a policy file without retraining (:func:`gcs.policy.files.export_sb3`).
  ``normalize_images=False`` because the network scales by 1/255 itself: SB3's own scaling would
  divide twice. The observation space must be ``Box(0, 255, (1, 128, 128), uint8)``.
- :class:`DPPONet`, a plain ``nn.Module`` actor-critic for inference without SB3:
  ``forward(obs_uint8) -> (logits, value)``, logits always fp32. ``bf16=True`` runs the trunk
  under CPU/CUDA bf16 autocast while heads, logits and log-probabilities stay fp32;
  ``channels_last=True`` keeps conv activations in NHWC (faster with oneDNN on many CPUs).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from shared.view import VIEW_SIZE

N_ACTIONS = 49
FEATURES_DIM = 128
OBS_SHAPE = (1, VIEW_SIZE, VIEW_SIZE)
#: The trunk's hidden dense sizes (the paper's), ending in the features fed to the heads.
DENSE = (1024, 256, FEATURES_DIM)


def obs_space(size: int = VIEW_SIZE) -> gym.spaces.Box:
    """The observation space the network expects: one uint8 depth-view channel."""
    return gym.spaces.Box(low=0, high=255, shape=(1, size, size), dtype=np.uint8)


class DPPOTrunk(nn.Module):
    """Conv stack + dense 1024-256-128 (ReLU): 0..255 input -> 128-d features."""

    def __init__(self, in_channels: int = 1, size: int = VIEW_SIZE, dense: tuple[int, ...] = DENSE) -> None:
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(in_channels, 96, kernel_size=7, stride=4, padding=0),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(96, 64, kernel_size=5, stride=1, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(64, 64, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = int(self.cnn(torch.zeros(1, in_channels, size, size)).shape[1])
        self.n_flatten = n_flat
        layers: list[nn.Module] = []
        prev = n_flat
        for width in dense:
            layers += [nn.Linear(prev, width), nn.ReLU(inplace=True)]
            prev = width
        self.fc = nn.Sequential(*layers)
        self.features_dim = prev

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs``: (B, C, H, W), values 0..255 (uint8 or float) -> (B, 128) features."""
        x = obs.to(torch.float32) * (1.0 / 255.0)
        return self.fc(self.cnn(x))


class DPPOExtractor(BaseFeaturesExtractor):
    """SB3 features extractor: the :class:`DPPOTrunk` (features = the 128-d last dense layer).

    Needs ``normalize_images=False`` in ``policy_kwargs`` (see :func:`sb3_policy_kwargs`).
    """

    def __init__(self, observation_space: gym.Space[Any], dense: tuple[int, ...] = DENSE) -> None:
        shape = getattr(observation_space, "shape", None)
        if not isinstance(observation_space, gym.spaces.Box) or shape is None or len(shape) != 3:
            raise ValueError(f"DPPOExtractor needs a Box (C, H, W) image space, got {observation_space}")
        c, h, w = shape
        if h != w:
            raise ValueError(f"DPPOExtractor needs a square view (C, N, N), got {shape}")
        super().__init__(observation_space, features_dim=dense[-1])
        self.trunk = DPPOTrunk(in_channels=int(c), size=int(h), dense=dense)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.trunk(observations)


def sb3_policy_kwargs() -> dict[str, Any]:
    """The ``policy_kwargs`` the trainer passes to ``PPO("CnnPolicy", ...)`` (see module doc)."""
    return dict(
        features_extractor_class=DPPOExtractor,
        features_extractor_kwargs={},
        net_arch=[],
        normalize_images=False,
        share_features_extractor=True,
    )


class DPPONet(nn.Module):
    """Actor-critic for inference: ``forward(obs_uint8) -> (logits (B, 49) fp32, value (B,) fp32)``.

    Weight names: ``trunk.*`` (= SB3 ``features_extractor.trunk.*``), ``action_net.*``,
    ``value_net.*`` (= SB3's own head names).
    """

    def __init__(
        self,
        n_actions: int = N_ACTIONS,
        size: int = VIEW_SIZE,
        *,
        channels_last: bool = False,
        bf16: bool = False,
    ) -> None:
        super().__init__()
        self.size = size
        self.trunk = DPPOTrunk(in_channels=1, size=size)
        self.action_net = nn.Linear(self.trunk.features_dim, n_actions)
        self.value_net = nn.Linear(self.trunk.features_dim, 1)
        self.channels_last = False
        self.bf16 = bf16
        if channels_last:
            self.set_channels_last(True)

    def set_channels_last(self, on: bool = True) -> DPPONet:
        fmt = torch.channels_last if on else torch.contiguous_format
        self.trunk.cnn.to(memory_format=fmt)  # type: ignore[call-overload]
        self.channels_last = on
        return self

    def _prepare(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim == 2:
            obs = obs[None, None]
        elif obs.ndim == 3:
            obs = obs[:, None]
        if obs.ndim != 4 or obs.shape[1] != 1:
            raise ValueError(
                f"expected (B, 1, H, W), (B, H, W) or (H, W) depth views, got {tuple(obs.shape)}"
            )
        if self.channels_last:
            obs = obs.contiguous(memory_format=torch.channels_last)
        return obs

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """128-d features, fp32 whatever the autocast setting."""
        x = self._prepare(obs)
        if self.bf16:
            dev = x.device.type if x.device.type in ("cpu", "cuda") else "cpu"
            with torch.autocast(device_type=dev, dtype=torch.bfloat16):
                f = self.trunk(x)
            return f.float()
        return self.trunk(x)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features(obs)
        # Heads outside autocast: logits and log-probs in fp32 (softmax over 49 is precision-sensitive).
        return self.action_net(f), self.value_net(f).squeeze(-1)

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        logits, _ = self.forward(obs)
        return torch.log_softmax(logits, dim=-1)


def param_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
