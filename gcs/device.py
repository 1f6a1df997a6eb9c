"""The one place that picks where torch runs: ``--device auto|cpu|cuda[:N]`` for every GCS program.

``gcs fly``, ``gcs eval``, ``gcs train``, ``gcs depth-*`` and the benchmarks take the same flag
(:class:`DeviceOptions`, :func:`add_device_arg`) and resolve it here (:func:`resolve_device`,
:func:`device_from_args`):
``auto`` (the default) is the first CUDA device when torch sees one, else the CPU; ``cuda`` or
``cuda:N`` without such a device is a :class:`DeviceError` whose message is one line saying why
(a CPU-only torch build, or no GPU visible), which the programs print and exit with status 2
before doing any work.

Also here, so that every user decides the same way: the reduced-precision autocast dtype per
device (:func:`autocast_dtype`), onnxruntime's execution providers for a device
(:func:`onnx_providers`), what counts as a device failure in flight (:func:`is_device_error`) and
the CUDA-context note of ``gcs eval --jobs N`` (:func:`cuda_contexts_note`).

Importing this module does not import torch (``--help`` stays fast); the functions that need it
import it when called.
"""

from __future__ import annotations

import argparse
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.dataclass_cli import ArgumentAdder, add_dataclass_args, dataclass_from_args

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

DEFAULT_DEVICE = "auto"
_SPEC = re.compile(r"^(auto|cpu|cuda)(?::(\d+))?$")
CUDA_PROVIDER = "CUDAExecutionProvider"
CPU_PROVIDER = "CPUExecutionProvider"
#: How to get a CUDA build of torch (scripts/setup.sh); named in the error when torch has none.
CUDA_INSTALL_HINT = "make setup TORCH=cuda"


class DeviceError(ValueError):
    """A ``--device`` this machine cannot honour; the message is one line."""


def parse_device_spec(spec: str) -> tuple[str, int | None]:
    """``"auto" | "cpu" | "cuda" | "cuda:N"`` -> (kind, index or None); anything else is refused."""
    m = _SPEC.match(spec.strip().lower())
    if m is None or (m.group(2) is not None and m.group(1) != "cuda"):
        raise DeviceError(f"--device {spec}: expected auto, cpu, cuda or cuda:N")
    return m.group(1), None if m.group(2) is None else int(m.group(2))


def resolve_device(
    spec: str = DEFAULT_DEVICE,
    *,
    cuda_count: int | None = None,
    torch_version: str | None = None,
    cuda_version: str | None = None,
) -> torch.device:
    """The torch device ``spec`` means on this machine; raises :class:`DeviceError` if it has none.

    ``cuda_count``, ``torch_version`` and ``cuda_version`` default to what the installed torch
    reports (``torch.cuda.device_count()``, ``torch.__version__``, ``torch.version.cuda``); tests
    pass them to play a machine with or without a GPU.
    """
    import torch

    kind, index = parse_device_spec(spec)
    if kind == "cpu":
        return torch.device("cpu")
    if cuda_count is None:
        cuda_count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if torch_version is None:
        torch_version = torch.__version__
        cuda_version = torch.version.cuda
    if kind == "auto":
        return torch.device("cuda", 0) if cuda_count > 0 else torch.device("cpu")
    if cuda_count == 0:
        if not cuda_version:
            why = f"torch {torch_version} is built without CUDA (install the CUDA build: {CUDA_INSTALL_HINT})"
        else:
            why = (
                f"torch {torch_version} (CUDA {cuda_version}) sees no CUDA device "
                "(no GPU, no driver, or CUDA_VISIBLE_DEVICES hides it)"
            )
        raise DeviceError(f"--device {spec}: {why}; use --device cpu or auto")
    index = index or 0
    if index >= cuda_count:
        raise DeviceError(
            f"--device {spec}: torch sees {cuda_count} CUDA device{'s' if cuda_count > 1 else ''} "
            f"(cuda:0..cuda:{cuda_count - 1})"
        )
    return torch.device("cuda", index)


def describe_device(device: torch.device) -> str:
    """One line for the start-up log: the device, its name and memory, torch's version, threads."""
    import torch

    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        return (
            f"{device} ({p.name}, {p.total_memory / 2**30:.1f} GiB, compute {p.major}.{p.minor}; "
            f"torch {torch.__version__}, CUDA {torch.version.cuda})"
        )
    return f"cpu ({torch.get_num_threads()} torch threads; torch {torch.__version__})"


@dataclass(frozen=True)
class DeviceOptions:
    """The ``--device`` option, a config that is its own CLI (:mod:`shared.dataclass_cli`)."""

    #: Where torch runs depth, policy and learner: auto, cpu, cuda or cuda:N.
    device: str = field(
        default=DEFAULT_DEVICE,
        metadata={
            "metavar": "auto|cpu|cuda[:N]",
            "help_default": f"{DEFAULT_DEVICE}: the first CUDA device when torch sees one, else the CPU",
        },
    )

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> DeviceOptions:
        """The option as given (``auto`` where ``--device`` was not)."""
        return dataclass_from_args(cls, args)

    def resolve(self, what: str = "") -> torch.device:
        """The torch device this means here, logged with its name; raises :class:`DeviceError`."""
        device = resolve_device(self.device or DEFAULT_DEVICE)
        log.info("device%s: %s", f" for {what}" if what else "", describe_device(device))
        return device


def add_device_arg(parser: ArgumentAdder) -> None:
    """The ``--device`` flag, the same in every program: :class:`DeviceOptions` as flags."""
    add_dataclass_args(parser, DeviceOptions)


def device_from_args(args: argparse.Namespace, what: str = "") -> torch.device:
    """Resolve ``--device`` (:class:`DeviceOptions`) and log it with the device's name.

    Raises :class:`DeviceError` where this machine has no such device."""
    return DeviceOptions.from_args(args).resolve(what)


def autocast_dtype(device: torch.device | str, bf16: bool | None) -> torch.dtype | None:
    """Reduced-precision autocast for a large network (Depth Anything) on ``device``; None = fp32.

    ``bf16=None`` (auto): on a CPU, bf16 where it has native bf16 instructions (AVX512-BF16,
    AMX: 1.6-3x faster here), else fp32; on CUDA, fp16 (tensor cores on every CUDA GPU, and
    fp16's 10-bit mantissa keeps more precision than bf16's 7 bits at Depth Anything's value
    range; bf16 is only fast from Ampere on). ``True``: bf16 everywhere. ``False``: fp32.
    """
    import torch

    kind = torch.device(device).type
    if bf16 is True:
        return torch.bfloat16
    if bf16 is False:
        return None
    if kind == "cuda":
        return torch.float16
    return torch.bfloat16 if cpu_has_bf16() else None


def cpu_has_bf16() -> bool:
    """True where the CPU has native bf16 matrix instructions (AVX512-BF16 or AMX)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def bf16_supported(device: torch.device) -> bool:
    """Whether bf16 autocast is native on ``device``: a CPU with AVX512-BF16 or AMX, CUDA from Ampere on.

    A CPU without them emulates bf16, and the trainer's trunk then runs slower than in fp32 (one
    PPO epoch over 512 samples: 7.9 s bf16 against 2.6 s fp32 channels-last on this session's
    Xeon, ``bench/train.py``), so the config's ``bf16`` is ignored there, and said once.
    """
    import torch

    if device.type != "cuda":
        return cpu_has_bf16()
    return bool(torch.cuda.is_bf16_supported())


def onnx_providers(available: Sequence[str], device: torch.device | str) -> list[Any]:
    """onnxruntime execution providers for ``device``, from ``onnxruntime.get_available_providers()``.

    CUDA (with the device index) then the CPU as fallback when the device is CUDA and the
    onnxruntime build has the CUDA provider (the ``onnxruntime-gpu`` package); else the CPU
    alone. Pure: tests pass fake provider lists.
    """
    import torch

    dev = torch.device(device)
    if dev.type == "cuda" and CUDA_PROVIDER in available:
        return [(CUDA_PROVIDER, {"device_id": int(dev.index or 0)}), CPU_PROVIDER]
    return [CPU_PROVIDER]


def provider_note(available: Sequence[str], device: torch.device | str, chosen: Sequence[Any]) -> str:
    """What :func:`onnx_providers` chose, and why, for the start-up log."""
    names = [c[0] if isinstance(c, tuple) else str(c) for c in chosen]
    note = f"onnxruntime providers {', '.join(names)}"
    if str(device).startswith("cuda") and CUDA_PROVIDER not in names:
        note += (
            f" (--device {device} but this onnxruntime has no {CUDA_PROVIDER}: install onnxruntime-gpu; "
            f"available: {', '.join(available) or 'none'})"
        )
    return note


#: Words in a RuntimeError's message that mean the accelerator (not the input) failed.
_DEVICE_WORDS = (
    "cuda",
    "cudnn",
    "cublas",
    "cufft",
    "nccl",
    "device-side assert",
    "out of memory",
    "hip error",
)


def is_device_error(exc: BaseException) -> bool:
    """True for a failure of the accelerator under torch (CUDA error, out of memory, lost device).

    torch raises these as ``RuntimeError`` or subclasses (``torch.cuda.OutOfMemoryError``,
    ``torch.AcceleratorError``) with the library's words in the message; recognised by type name
    and message so that callers need not import torch.
    """
    if not isinstance(exc, RuntimeError):
        return False
    if type(exc).__name__ in ("OutOfMemoryError", "AcceleratorError", "CudaError"):
        return True
    text = str(exc).lower()
    return any(w in text for w in _DEVICE_WORDS)


def cuda_contexts_note(device: str, jobs: int, cells: int) -> str | None:
    """How many CUDA contexts ``gcs eval --jobs N`` makes on one GPU (None when on the CPU)."""
    if not device.startswith("cuda"):
        return None
    procs = min(jobs, cells) if jobs > 1 and cells > 1 else 1
    if procs == 1:
        return f"{device}: 1 process, 1 CUDA context"
    return (
        f"{device}: {procs} worker processes share this GPU, one CUDA context each "
        f"(each holds a few hundred MiB before any tensor; memory per worker is logged as cells end)"
    )


def cuda_memory(device: torch.device | str) -> dict[str, float]:
    """This process's CUDA memory on ``device`` (MiB): allocator peak and reserved, and the GPU's use."""
    import torch

    dev = torch.device(device)
    if dev.type != "cuda" or not torch.cuda.is_available():
        return {}
    free, total = torch.cuda.mem_get_info(dev)
    return {
        "max_allocated_mib": torch.cuda.max_memory_allocated(dev) / 2**20,
        "max_reserved_mib": torch.cuda.max_memory_reserved(dev) / 2**20,
        "gpu_used_mib": (total - free) / 2**20,
        "gpu_total_mib": total / 2**20,
    }


def format_cuda_memory(label: str, mem: Mapping[str, float]) -> str | None:
    """One log line for :func:`cuda_memory`'s figures (None when there are none: the CPU)."""
    if not mem:
        return None
    return (
        f"{label}: CUDA peak {mem['max_allocated_mib']:.0f} MiB allocated, {mem['max_reserved_mib']:.0f} MiB "
        f"reserved by this process (+ its context); GPU {mem['gpu_used_mib']:.0f} of "
        f"{mem['gpu_total_mib']:.0f} MiB in use"
    )
