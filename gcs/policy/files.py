"""Policy files: weights plus the contract they were trained under, checked at load.

Names the trainer uses (stable API)::

    from gcs.policy.net import DPPOExtractor, DPPONet, sb3_policy_kwargs
    from gcs.policy.files import contract_from_settings, make_contract, export_sb3, stamp_sb3_zip, load_policy

    model = PPO("CnnPolicy", env, policy_kwargs=sb3_policy_kwargs(), ...)
    contract = contract_from_settings(env.unwrapped.policy_settings())  # what the env used
    model.save("run/ckpt.zip"); stamp_sb3_zip("run/ckpt.zip", contract, meta={...})
    export_sb3(model, "models/policy.pt", contract, meta={"steps": 1_000_000, ...})

    pol = load_policy("models/policy.pt", make_contract(motion="step"))  # or the stamped .zip
    action, probs = pol.act(view_u8)        # (128, 128) uint8 -> int 0..48, float32[49]

Errors: a missing file raises ``FileNotFoundError`` naming the path and what was expected; a
foreign or incompatible file ``PolicyFileError``; another contract ``ContractMismatchError``
whose ``differences`` lists each field (``"grid.step_m: policy 0.4, here 0.5"``).

Format of a ``.pt`` policy file (``torch.save`` of a plain dict, loadable with
``torch.load(weights_only=True)``)::

    {"format": "mavnav-policy", "format_version": 2,
     "arch": "dppo-cnn-v1", "n_actions": 49, "view_size": 128,
     "state_dict": DPPONet.state_dict(),     # trunk.*, action_net.*, value_net.*
     "contract": make_contract(...),        # JSON-able, compared at load
     "mirror_average": False,               # version 2: how to act (below); version 1 files: False
     "meta": {...}}                          # JSON-able, free-form (steps, seed, git commit, ...)

``mirror_average``: act on the mean of the logits for the view and, with every action mirrored
(yaw reversed), for the view flipped left to right. A left-right mirror of an indoor scene is
as likely as the scene, so the best policy is mirror-symmetric; a trained network need not be
(one can learn to prefer one way round). Averaging makes it symmetric at the cost of a batch of two.

An SB3 PPO checkpoint zip loads too (:func:`load_policy` maps ``features_extractor.trunk.*`` ->
``trunk.*`` and keeps ``action_net``/``value_net``); its contract lives in the zip as
``mavnav_contract.json`` (written by :func:`stamp_sb3_zip`; SB3's own loader ignores non-.pth
members) or beside it as ``<zip>.contract.json``. A checkpoint without a contract is refused.

The contract (:func:`make_contract`)::

    {"obs": "relative-inverse-depth-u8" | "rgb-u8", "view": ViewContract().to_dict(),
     "grid": {"steps": 7, "hfov_deg": 70.0, "vfov_deg": 56.0, "fov_divisor": 1.5, "step_m": 0.4},
     "motion": "step" | "rc", "rc": {"period_s", "cm_s_per_unit", "deg_s_per_unit"} (rc only)}
"""

from __future__ import annotations

import functools
import io
import json
import logging
import math
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from gcs.policy.net import N_ACTIONS, DPPONet
from shared.grid import ActionGrid, RcCalibration
from shared.policy_settings import ObsKind, PolicySettings
from shared.view import VIEW_SIZE, ViewContract, ViewContractError

log = logging.getLogger(__name__)

FORMAT = "mavnav-policy"
FORMAT_VERSION = 2
#: Versions this build reads: 1 lacks ``mirror_average`` (read as False).
READABLE_VERSIONS = (1, 2)
ARCH = "dppo-cnn-v1"
OBS_KIND = "relative-inverse-depth-u8"
RGB_OBS_KIND = "rgb-u8"
CONTRACT_MEMBER = "mavnav_contract.json"
Motion = Literal["step", "rc"]


class ContractMismatchError(ValueError):
    """A policy trained under another contract than the one it would fly under."""

    def __init__(self, path: str, differences: list[str]) -> None:
        self.path = path
        self.differences = differences
        super().__init__(f"policy {path} was trained under another contract: " + "; ".join(differences))


class PolicyFileError(ValueError):
    """A file that is not a usable policy (wrong format, wrong architecture, no contract)."""


def contract_from_settings(settings: PolicySettings) -> dict[str, Any]:
    """The contract of an env's settings (``env.unwrapped.policy_settings()``): the one builder.

    The trainer stamps what the env instance it trained on reports and the evaluation checks a
    policy against the env it flies in, so neither can fall back on a default step or period.
    """
    return make_contract(
        grid=settings.grid,
        view=settings.view,
        motion=settings.motion,
        rc_period_s=settings.rc_period_s,
        rc_calibration=settings.rc_calibration,
        obs=settings.obs,
    )


def env_policy_settings(env: Any) -> PolicySettings:
    """``env.unwrapped.policy_settings()``, or a ValueError saying the env declares none."""
    fn = getattr(getattr(env, "unwrapped", env), "policy_settings", None)
    if not callable(fn):
        spec = getattr(env, "spec", None)
        raise ValueError(
            f"env {spec.id if spec is not None else type(env).__name__} declares no "
            "policy_settings(): the contract of a policy trained or flown on it is unknown "
            "(shared.policy_settings)"
        )
    settings = fn()
    if not isinstance(settings, PolicySettings):
        raise ValueError(f"policy_settings() returned {type(settings).__name__}, not PolicySettings")
    return settings


def make_contract(
    *,
    grid: ActionGrid | None = None,
    view: ViewContract | None = None,
    motion: Motion = "step",
    rc_period_s: float | None = None,
    rc_calibration: RcCalibration | None = None,
    obs: ObsKind = "depth",
) -> dict[str, Any]:
    """The JSON-able contract of a configuration (what the env trained with, what fly flies with)."""
    grid = grid or ActionGrid()
    view = view or ViewContract()
    out: dict[str, Any] = {
        # An RGB policy must never be flown on the depth view: its input kind differs.
        "obs": OBS_KIND if obs == "depth" else RGB_OBS_KIND,
        "view": view.to_dict(),
        "grid": {
            "steps": grid.steps,
            "hfov_deg": float(grid.hfov_deg),
            "vfov_deg": float(grid.vfov_deg),
            "fov_divisor": float(grid.fov_divisor),
            "step_m": float(grid.step_m),
        },
        "motion": motion,
    }
    if motion == "rc":
        if rc_period_s is None:
            raise ValueError("an rc contract needs rc_period_s (the control period)")
        cal = rc_calibration or RcCalibration()
        out["rc"] = {
            "period_s": float(rc_period_s),
            "cm_s_per_unit": float(cal.cm_s_per_unit),
            "deg_s_per_unit": float(cal.deg_s_per_unit),
        }
    elif motion != "step":
        raise ValueError(f"unknown motion mode {motion!r} (step or rc)")
    return out


def read_contract(contract: Mapping[str, Any], where: str = "policy") -> dict[str, Any]:
    """A recorded contract as this build reads it: its view through ``ViewContract.from_dict``.

    A file written before the view contract had versions carries none and reads as version 1
    (the view it was trained on); a view version this build does not know is a
    :class:`PolicyFileError` naming the versions it reads.
    """
    out = dict(contract)
    try:
        out["view"] = ViewContract.from_dict(out.get("view") or {}).to_dict()
    except ViewContractError as e:
        raise PolicyFileError(f"{where}: {e}") from None
    return out


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9)
    return bool(a == b)


def contract_diff(expected: Mapping[str, Any], actual: Mapping[str, Any]) -> list[str]:
    """Human-readable differences, one per field (``grid.step_m: policy 0.5, here 0.4``)."""
    e, a = _flatten(expected), _flatten(actual)
    diffs: list[str] = []
    for k in sorted(set(e) | set(a)):
        if k not in a:
            diffs.append(f"{k}: policy has none, here {e[k]!r}")
        elif k not in e:
            diffs.append(f"{k}: policy {a[k]!r}, here none")
        elif not _same(e[k], a[k]):
            diffs.append(f"{k}: policy {a[k]!r}, here {e[k]!r}")
    return diffs


@dataclass
class Policy:
    """A loaded network with its contract; ``act`` maps one uint8 view to an action."""

    net: DPPONet
    contract: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    path: str = ""
    #: Act on the mean of the view's logits and the mirrored view's, mirrored back (module doc).
    mirror_average: bool = False

    @property
    def name(self) -> str:
        return Path(self.path).name if self.path else "dppo"

    @property
    def view(self) -> ViewContract:
        """The view contract it was trained on (the pilot must make that view to fly it)."""
        return ViewContract.from_dict(self.contract.get("view") or {})

    @property
    def device(self) -> torch.device:
        """Where the network's weights are (``load_policy(device=...)``)."""
        return next(self.net.parameters()).device

    @torch.inference_mode()
    def probs(self, view_u8: np.ndarray) -> np.ndarray:
        """The 49 action probabilities (float32) for one (128, 128) uint8 view."""
        dev = self.device
        if not self.mirror_average:
            logits, _ = self.net(torch.from_numpy(np.ascontiguousarray(view_u8)).to(dev))
            return torch.softmax(logits[0], dim=-1).cpu().numpy().astype(np.float32)
        v = np.asarray(view_u8).reshape(1, 1, VIEW_SIZE, VIEW_SIZE)
        mean, _ = mirror_mean(self.net, torch.from_numpy(np.ascontiguousarray(v)).to(dev))
        return torch.softmax(mean[0], dim=-1).cpu().numpy().astype(np.float32)

    def act(self, view_u8: np.ndarray, rng: np.random.Generator | None = None) -> tuple[int, np.ndarray]:
        """(action, probs): the most likely action, or a sample when ``rng`` is given."""
        p = self.probs(view_u8)
        if rng is None:
            return int(np.argmax(p)), p
        return int(rng.choice(len(p), p=p / p.sum())), p


def mirror_mean(net: DPPONet, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``mirror_average`` acting (module doc) for views ``x`` (B, 1, H, W): the mean of the logits
    for each view and, mirrored back, for it flipped left-right; the values' mean beside them.
    One batch of 2B through ``net``; the DAgger student is fitted and flown through this too."""
    logits, value = net(torch.cat([x, torch.flip(x, dims=[3])]))
    n = len(x)
    return (logits[:n] + logits[n:][:, _mirror_index().to(logits.device)]) / 2, (value[:n] + value[n:]) / 2


@functools.cache
def _mirror_index() -> torch.Tensor:
    grid = ActionGrid()
    # A normal tensor even when first asked for under inference mode (``Policy.probs``): the
    # cached index is also used where autograd records it (the DAgger fit).
    with torch.inference_mode(False):
        return torch.tensor([grid.mirror(a) for a in range(grid.n_actions)])


def _check_json(what: str, obj: Mapping[str, Any]) -> dict[str, Any]:
    try:
        return dict(json.loads(json.dumps(obj)))
    except (TypeError, ValueError) as e:
        raise ValueError(f"policy {what} must be JSON-able: {e}") from None


def save_policy(
    path: str | Path,
    net: DPPONet,
    contract: Mapping[str, Any],
    meta: Mapping[str, Any] | None = None,
    *,
    mirror_average: bool = False,
) -> Path:
    """Write a ``.pt`` policy file (format in the module docstring); returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": ARCH,
        "n_actions": int(net.action_net.out_features),
        "view_size": int(net.size),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()},
        "contract": _check_json("contract", contract),
        "mirror_average": bool(mirror_average),
        "meta": _check_json("meta", meta or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)  # atomic: a reader never sees half a file
    return path


def _map_sb3_state_dict(sd: Mapping[str, torch.Tensor], where: str) -> dict[str, torch.Tensor]:
    """SB3 ActorCriticCnnPolicy state dict -> DPPONet state dict (refusing shapes it can't map)."""
    extra_mlp = [k for k in sd if k.startswith("mlp_extractor.")]
    if extra_mlp:
        raise PolicyFileError(
            f"{where}: SB3 policy has mlp_extractor layers ({extra_mlp[0]}, ...): train with net_arch=[] "
            "(gcs.policy.net.sb3_policy_kwargs()) so the heads sit on the 128-d features"
        )
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        if k.startswith("features_extractor.trunk."):
            out["trunk." + k[len("features_extractor.trunk.") :]] = v
        elif k.startswith(("action_net.", "value_net.")):
            out[k] = v
    if not any(k.startswith("trunk.") for k in out):
        raise PolicyFileError(
            f"{where}: no features_extractor.trunk.* weights: was it trained with DPPOExtractor "
            "(policy_kwargs=gcs.policy.net.sb3_policy_kwargs())?"
        )
    # A separate critic trunk (share_features_extractor=False) has no place in DPPONet.
    for k, v in sd.items():
        if k.startswith("vf_features_extractor.trunk."):
            twin = "features_extractor." + k[len("vf_features_extractor.") :]
            if twin in sd and not torch.equal(sd[twin], v):
                raise PolicyFileError(
                    f"{where}: the SB3 policy has a separate critic trunk: "
                    "train with share_features_extractor=True"
                )
    return out


def _net_from_state_dict(
    sd: Mapping[str, torch.Tensor], where: str, bf16: bool, channels_last: bool
) -> DPPONet:
    n_actions = int(sd["action_net.weight"].shape[0]) if "action_net.weight" in sd else N_ACTIONS
    if n_actions != N_ACTIONS:
        raise PolicyFileError(f"{where}: the policy has {n_actions} actions, the grid {N_ACTIONS}")
    net = DPPONet(n_actions=n_actions, size=VIEW_SIZE)
    try:
        net.load_state_dict(dict(sd), strict=True)
    except RuntimeError as e:
        raise PolicyFileError(f"{where}: weights do not fit the D-PPO network ({ARCH}): {e}") from None
    net.eval()
    net.bf16 = bf16
    if channels_last:
        net.set_channels_last(True)
    return net


def _is_sb3_zip(path: Path) -> bool:
    """An SB3 checkpoint (a zip holding ``policy.pth``); torch.save files are zips too, without it."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as zf:
        return "policy.pth" in zf.namelist()


def _read_sb3_zip(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any] | None, dict[str, Any]]:
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        if "policy.pth" not in names:
            raise PolicyFileError(f"{path}: a zip without policy.pth is not an SB3 checkpoint")
        # SB3 saves the tensors where they were (cuda:0 for a GPU run): map them to the CPU first.
        sd = torch.load(io.BytesIO(zf.read("policy.pth")), map_location="cpu", weights_only=True)
        stamp = json.loads(zf.read(CONTRACT_MEMBER)) if CONTRACT_MEMBER in names else None
        data = zf.read("data") if "data" in names else None
    sidecar = path.with_name(path.name + ".contract.json")
    if stamp is None and sidecar.is_file():
        stamp = json.loads(sidecar.read_text())
    contract = stamp.get("contract") if stamp else None
    meta = dict(stamp.get("meta", {})) if stamp else {}
    meta.setdefault("source", f"sb3:{path.name}")
    _check_sb3_kwargs(path, data)
    return sd, contract, meta


def _check_sb3_kwargs(path: Path, data: bytes | None) -> None:
    """Refuse a checkpoint whose readable policy_kwargs show SB3 scaling images itself."""
    if data is None:
        return
    try:
        kwargs = json.loads(data).get("policy_kwargs") or {}
    except (ValueError, AttributeError):
        return
    # SB3's default is normalize_images=True: absent means SB3 divided by 255 before our trunk did.
    if isinstance(kwargs, dict) and kwargs.get("normalize_images", True) is not False:
        raise PolicyFileError(
            f"{path}: trained with normalize_images=True: the network would see 1/255 twice; "
            "use gcs.policy.net.sb3_policy_kwargs()"
        )


def load_policy(
    path: str | Path,
    expected_contract: Mapping[str, Any] | None = None,
    *,
    bf16: bool = False,
    channels_last: bool = False,
    device: torch.device | str = "cpu",
) -> Policy:
    """Load a ``.pt`` policy file or an SB3 PPO checkpoint zip, its network on ``device``.

    Refuses (``ContractMismatchError``) a contract other than ``expected_contract``, naming each
    difference; ``expected_contract=None`` skips the check (inspection tools only). Tensors are
    read with ``map_location="cpu"`` whatever device wrote them, checked there, then moved.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"policy file not found: {path} (expected a .pt written by "
            "gcs.policy.files.save_policy/export_sb3 "
            "or an SB3 PPO checkpoint .zip stamped with a contract; or use --policy heuristic)"
        )
    where = str(path)
    mirror = False  # a training checkpoint acts as PPO trained it
    if _is_sb3_zip(path):
        sb3_sd, contract, meta = _read_sb3_zip(path)
        if contract is None:
            raise PolicyFileError(
                f"{where}: SB3 checkpoint carries no contract: stamp it with "
                "gcs.policy.files.stamp_sb3_zip(zip, make_contract(...)) or export it with export_sb3"
            )
        sd = _map_sb3_state_dict(sb3_sd, where)
    else:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises several types for a file that is not its format
            raise PolicyFileError(f"{where}: not a policy file ({type(e).__name__}: {e})") from None
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            raise PolicyFileError(f"{where}: not a {FORMAT} file")
        if blob.get("format_version") not in READABLE_VERSIONS:
            raise PolicyFileError(
                f"{where}: policy format version {blob.get('format_version')}, "
                f"this build reads {', '.join(map(str, READABLE_VERSIONS))}"
            )
        mirror = bool(blob.get("mirror_average", False))
        if blob.get("arch") != ARCH:
            raise PolicyFileError(f"{where}: architecture {blob.get('arch')!r}, this build runs {ARCH!r}")
        sd, contract, meta = blob["state_dict"], blob.get("contract"), dict(blob.get("meta") or {})
        if not isinstance(contract, dict):
            raise PolicyFileError(f"{where}: the policy file carries no contract")
    contract = read_contract(contract, where)
    if expected_contract is not None:
        diffs = contract_diff(expected_contract, contract)
        if diffs:
            raise ContractMismatchError(where, diffs)
    net = _net_from_state_dict(sd, where, bf16, channels_last).to(torch.device(device))
    return Policy(net=net, contract=dict(contract), meta=meta, path=where, mirror_average=mirror)


def _sb3_policy_state(model_or_zip: Any) -> tuple[dict[str, torch.Tensor], str, dict[str, Any]]:
    if isinstance(model_or_zip, str | Path):
        p = Path(model_or_zip)
        if not p.is_file():
            raise FileNotFoundError(f"SB3 checkpoint not found: {p} (expected a PPO .zip from model.save)")
        sd, _, meta = _read_sb3_zip(p)
        return sd, str(p), meta
    policy = getattr(model_or_zip, "policy", model_or_zip)
    if getattr(policy, "normalize_images", False):
        raise PolicyFileError(
            "the SB3 policy was built with normalize_images=True: the network would see 1/255 twice; "
            "use gcs.policy.net.sb3_policy_kwargs()"
        )
    return dict(policy.state_dict()), type(model_or_zip).__name__, {}


def export_sb3(
    model_or_zip: Any,
    path: str | Path,
    contract: Mapping[str, Any],
    meta: Mapping[str, Any] | None = None,
    *,
    mirror_average: bool = False,
) -> Path:
    """Write a ``.pt`` policy file from an SB3 PPO model (or its checkpoint zip); returns the path.

    The exported network's logits equal the SB3 policy's action logits on the same observation.
    """
    sd, where, zmeta = _sb3_policy_state(model_or_zip)
    net = _net_from_state_dict(_map_sb3_state_dict(sd, where), where, bf16=False, channels_last=False)
    return save_policy(path, net, contract, {**zmeta, **(meta or {})}, mirror_average=mirror_average)


def stamp_sb3_zip(
    zip_path: str | Path, contract: Mapping[str, Any], meta: Mapping[str, Any] | None = None
) -> Path:
    """Embed the contract into an SB3 checkpoint zip (``mavnav_contract.json``; SB3 ignores it)."""
    p = Path(zip_path)
    if not p.is_file():
        raise FileNotFoundError(f"SB3 checkpoint not found: {p}")
    stamp = {
        "contract": _check_json("contract", contract),
        "meta": _check_json("meta", meta or {}),
    }
    with zipfile.ZipFile(p) as zf:
        if "policy.pth" not in zf.namelist():
            raise PolicyFileError(f"{p}: a zip without policy.pth is not an SB3 checkpoint")
        present = CONTRACT_MEMBER in zf.namelist()
        _check_sb3_kwargs(p, zf.read("data") if "data" in zf.namelist() else None)
    if present:
        # Rewrite without the old stamp: zip members cannot be replaced in place.
        buf = io.BytesIO()
        with zipfile.ZipFile(p) as src, zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as dst:
            for item in src.infolist():
                if item.filename != CONTRACT_MEMBER:
                    dst.writestr(item, src.read(item.filename))
            dst.writestr(CONTRACT_MEMBER, json.dumps(stamp, indent=1))
        p.write_bytes(buf.getvalue())
    else:
        with zipfile.ZipFile(p, "a", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(CONTRACT_MEMBER, json.dumps(stamp, indent=1))
    return p
