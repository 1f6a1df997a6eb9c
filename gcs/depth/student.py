"""The embedded student: a small CNN, RGB -> inverse depth, fast enough for a CPU pilot.

A student file says what its output means (``StudentMeta.output``): ``"inverse"``, relative
inverse depth (the shipped student; the scale and shift of each frame are unknown), or
``"metric"``, inverse depth in 1/m (``gcs depth-train --loss metric``); the backend of a metric
student gives metric depth (``kind == "metric"``), which version 2 of the view contract needs.

An encoder of five stride-2 stages (down to 1/32) and a U-Net decoder with skip connections back
to 1/2 resolution. Input 128x96 (the camera's 4:3, squashed like the view), output 64x48. Weights
live in a ``.safetensors`` file whose metadata carries the architecture, the preprocessing and the
span for the view contract, so a file is self-describing.
"""

from __future__ import annotations

import itertools
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from gcs.assets import shipped_student
from gcs.depth.base import DEPTH_OUTPUTS, DepthModelError, DepthOutput, check_rgb
from gcs.depth.preprocess import IMAGENET_MEAN, IMAGENET_STD, to_tensor_array
from shared.view import metres_from_inverse

log = logging.getLogger(__name__)

DEFAULT_STUDENT = shipped_student()
META_KEY = "mavnav_student"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class StudentConfig:
    """Architecture and input contract of a student network."""

    channels: tuple[int, ...] = (16, 24, 40, 64, 96)
    #: Network input (height, width) in pixels; the camera frame is squashed to it.
    input_hw: tuple[int, int] = (96, 128)
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StudentConfig:
        return cls(
            channels=tuple(int(c) for c in d["channels"]),
            input_hw=(int(d["input_hw"][0]), int(d["input_hw"][1])),
            mean=tuple(float(v) for v in d["mean"]),  # type: ignore[arg-type]
            std=tuple(float(v) for v in d["std"]),  # type: ignore[arg-type]
        )


def _cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class StudentNet(nn.Module):
    """(N, 3, H, W) normalised RGB -> (N, 1, H/2, W/2) relative inverse depth (near = large)."""

    def __init__(self, config: StudentConfig | None = None) -> None:
        super().__init__()
        self.config = config or StudentConfig()
        ch = self.config.channels
        self.enc = nn.ModuleList()
        cin = 3
        for i, c in enumerate(ch):
            self.enc.append(_cbr(cin, c, 2) if i == 0 else nn.Sequential(_cbr(cin, c, 2), _cbr(c, c)))
            cin = c
        self.dec = nn.ModuleList()
        for i in range(len(ch) - 1, 0, -1):
            self.dec.append(_cbr(cin + ch[i - 1], ch[i - 1]))
            cin = ch[i - 1]
        self.head = nn.Conv2d(cin, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips: list[torch.Tensor] = []
        for stage in self.enc:
            x = stage(x)
            skips.append(x)
        skips.pop()
        for block in self.dec:
            s = skips.pop()
            x = F.interpolate(x, size=s.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, s], dim=1))
        # Softplus keeps the output a positive inverse depth (any scale), as the view contract expects.
        return F.softplus(self.head(x))


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """Fold each eval-mode BatchNorm into the convolution before it (same output, fewer ops)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for mod in net.modules():
        if isinstance(mod, nn.Sequential):
            names = list(mod._modules)
            for a, b in itertools.pairwise(names):
                conv, bn = mod._modules[a], mod._modules[b]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    mod._modules[a] = fuse_conv_bn_eval(conv, bn)
                    mod._modules[b] = nn.Identity()
    return net


@dataclass
class StudentMeta:
    """What a student file says about itself (safetensors metadata, JSON under ``mavnav_student``)."""

    config: StudentConfig = field(default_factory=StudentConfig)
    #: Minimum span of the raw output for the view normalisation (see ``shared.view``).
    span_min: float = 0.02
    #: Free-form provenance: data, command, wall time, accuracy.
    provenance: dict[str, Any] = field(default_factory=dict)
    #: What the output is: relative inverse depth, or inverse depth in 1/m (module docstring).
    #: Files written before it existed say nothing: relative.
    output: DepthOutput = "inverse"

    def __post_init__(self) -> None:
        if self.output not in DEPTH_OUTPUTS:
            raise ValueError(f"student output must be 'inverse' or 'metric', got {self.output!r}")

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": FORMAT_VERSION,
                "config": self.config.to_dict(),
                "span_min": self.span_min,
                "output": self.output,
                "provenance": self.provenance,
            }
        )

    @classmethod
    def from_json(cls, text: str) -> StudentMeta:
        d = json.loads(text)
        if int(d.get("format", 0)) != FORMAT_VERSION:
            raise ValueError(f"student file format {d.get('format')!r}, this build reads {FORMAT_VERSION}")
        return cls(
            StudentConfig.from_dict(d["config"]),
            float(d["span_min"]),
            dict(d.get("provenance", {})),
            d.get("output", "inverse"),
        )


def save_student(path: Path, net: StudentNet, meta: StudentMeta) -> None:
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    save_file(state, str(path), metadata={META_KEY: meta.to_json()})


def load_student(path: str | Path | None = None) -> tuple[StudentNet, StudentMeta]:
    """The student network (eval mode, BatchNorm not folded) and its metadata; strict loading."""
    from safetensors import SafetensorError, safe_open

    p = Path(path) if path is not None else DEFAULT_STUDENT
    how = "Train one (`python -m gcs depth-train`) or name one with --depth-model or $MAVNAV_STUDENT_MODEL."
    if not p.is_file():
        raise DepthModelError(
            "student", p, ["a student .safetensors file (e.g. models/student/student.safetensors)"], how
        )
    try:
        with safe_open(str(p), framework="pt") as f:
            md = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except (SafetensorError, OSError) as e:
        raise DepthModelError("student", p, ["a readable .safetensors file"], f"{how} ({e})") from e
    if META_KEY not in md:
        raise DepthModelError(
            "student", p, [f"safetensors metadata {META_KEY!r} (written by gcs depth-train)"], how
        )
    meta = StudentMeta.from_json(md[META_KEY])
    net = StudentNet(meta.config)
    net.load_state_dict(state, strict=True)
    net.eval()
    return net, meta


class StudentBackend:
    """``student``: the shipped (or a given) student network, on the CPU or a CUDA ``device``.

    ``kind`` is the file's: ``"inverse"`` (relative; ``estimate`` returns the raw output) or
    ``"metric"`` (``estimate`` returns metres, the reciprocal of the network's 1/m).

    ``engine``: ``"torch"`` (eager, default) or ``"onnxruntime"`` (the same network exported in
    memory at load, about 1 s more to start; measured 1.2 ms against 5.9 ms a frame on this
    2-core machine under load, with a much shorter tail; on CUDA it uses onnxruntime's CUDA
    provider when the installed onnxruntime has one). ``amp``: ``"fp16"`` or ``"bf16"`` autocast
    for the torch engine (default None: fp32; the network is small enough that a GPU runs it
    launch-bound, and ``bench/gpu.py`` measures both with the output error against fp32).
    """

    name = "student"
    kind: DepthOutput = "inverse"
    diagnosis_only = False

    def __init__(
        self,
        model_path: str | Path | None = None,
        threads: int | None = None,
        engine: str = "torch",
        device: torch.device | str = "cpu",
        amp: str | None = None,
    ) -> None:
        t0 = time.perf_counter()
        if engine not in ("torch", "onnxruntime"):
            raise ValueError(f"student engine must be 'torch' or 'onnxruntime', got {engine!r}")
        if amp not in (None, "fp16", "bf16"):
            raise ValueError(f"student amp must be None, 'fp16' or 'bf16', got {amp!r}")
        net, self.meta = load_student(model_path)
        self.kind = self.meta.output
        self.path = Path(model_path) if model_path is not None else DEFAULT_STUDENT
        if threads:
            torch.set_num_threads(int(threads))
        self.device = torch.device(device)
        self.amp = {None: None, "fp16": torch.float16, "bf16": torch.bfloat16}[amp]
        # BatchNorm is folded on the CPU (the file's fp32 weights), then the network moves.
        self.net = fold_batchnorm(net)
        self.engine = engine
        self.span_min = float(self.meta.span_min)
        cfg = self.meta.config
        self._hw = cfg.input_hw
        self._mean, self._std = cfg.mean, cfg.std
        self._session: Any = None
        if engine == "onnxruntime":
            self._session = _onnx_session(self.net, self._hw, threads, self.device)
        else:
            self.net.to(self.device)
        where = f"{self.device}" + ("" if self.amp is None else f", {amp} autocast")
        log.info(
            "student depth %s loaded in %.0f ms (%s, %s)",
            self.path,
            1e3 * (time.perf_counter() - t0),
            engine,
            where,
        )

    def estimate(self, rgb: np.ndarray) -> np.ndarray:
        check_rgb(rgb)
        x = to_tensor_array(rgb, self._hw[0], self._hw[1], self._mean, self._std, "area")
        if self._session is not None:
            (y,) = self._session.run(None, {"image": x})
            return self._as_kind(np.asarray(y[0, 0], dtype=np.float32))
        amp = self.amp
        with (
            torch.inference_mode(),
            torch.autocast(self.device.type, dtype=amp or torch.bfloat16, enabled=amp is not None),
        ):
            out = self.net(torch.from_numpy(x).to(self.device, non_blocking=True))
        # .cpu() waits for the GPU: device errors surface here, inside the pilot's per-frame guard.
        return self._as_kind(out[0, 0].float().cpu().numpy())

    def _as_kind(self, y: np.ndarray) -> np.ndarray:
        """The network's output as ``kind`` says: as it is, or metres for a metric student."""
        if self.kind == "metric":
            return metres_from_inverse(y)
        return y


def _onnx_session(
    net: nn.Module, hw: tuple[int, int], threads: int | None, device: torch.device | str = "cpu"
) -> Any:
    import tempfile
    import warnings

    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="mavnav-student-") as tmp:
        path = Path(tmp) / "student.onnx"
        with warnings.catch_warnings():
            # The TorchScript exporter is deprecated in favour of one that needs onnxscript (not installed).
            warnings.simplefilter("ignore")
            torch.onnx.export(
                net,
                (torch.zeros(1, 3, *hw),),
                str(path),
                input_names=["image"],
                output_names=["depth"],
                dynamo=False,
            )
        model = path.read_bytes()
    from gcs.device import onnx_providers, provider_note

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads or 1)
    so.log_severity_level = 3
    available = ort.get_available_providers()
    providers = onnx_providers(available, device)
    session = ort.InferenceSession(model, so, providers=providers)
    log.info("student: %s", provider_note(available, device, session.get_providers()))
    return session
