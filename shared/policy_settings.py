"""What a policy's input and actions mean in one env: the settings its contract is built from.

An env that trains or evaluates policies declares them with a method ``policy_settings()``
(``sim.env.MavNavEnv`` does; reach it through ``env.unwrapped``). The trainer stamps a policy
file's contract from the settings of the env instance it trained on, and the evaluation checks a
policy against the env it flies in, so a run trained with another step length is stamped with
that step length, never with a default (``gcs.policy.files.contract_from_settings``). A remote
training worker sends the same settings as JSON in its info reply (:meth:`to_dict`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from shared.grid import ActionGrid, RcCalibration
from shared.view import DEFAULT_CONTRACT, ViewContract

ObsKind = Literal["depth", "rgb"]
Motion = Literal["step", "rc"]


@dataclass(frozen=True)
class PolicySettings:
    """The observation kind, view, action grid and motion mode of an env (module docstring)."""

    obs: ObsKind = "depth"
    grid: ActionGrid = field(default_factory=ActionGrid)
    motion: Motion = "step"
    #: The rc control period (s); rc motion only (None in step mode).
    rc_period_s: float | None = None
    rc_calibration: RcCalibration = field(default_factory=RcCalibration)
    view: ViewContract = DEFAULT_CONTRACT

    def __post_init__(self) -> None:
        if self.obs not in ("depth", "rgb"):
            raise ValueError(f"obs must be 'depth' or 'rgb', got {self.obs!r}")
        if self.motion not in ("step", "rc"):
            raise ValueError(f"motion must be 'step' or 'rc', got {self.motion!r}")
        if self.motion == "rc" and self.rc_period_s is None:
            raise ValueError("rc motion needs rc_period_s (the control period)")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON (nested dicts of numbers and strings)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicySettings:
        """The inverse of :meth:`to_dict`; raises ValueError naming what is wrong."""
        try:
            return cls(
                obs=data["obs"],
                grid=ActionGrid(**data["grid"]),
                motion=data["motion"],
                rc_period_s=None if data.get("rc_period_s") is None else float(data["rc_period_s"]),
                rc_calibration=RcCalibration(**data.get("rc_calibration", {})),
                view=ViewContract.from_dict(data.get("view", {})),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"not policy settings ({type(e).__name__}: {e}): {data!r}") from None
