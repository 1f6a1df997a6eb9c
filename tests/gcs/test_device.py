"""``--device``: resolution (on fake machines), the CLIs' refusal, autocast and onnxruntime's providers.

No GPU is needed: :func:`gcs.device.resolve_device` takes the CUDA device count and torch's
build as arguments, the provider choice takes a provider list, and the onnx backend is run
against a fake onnxruntime session that records what it was asked for.
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from gcs.__main__ import COMMANDS, main
from gcs.device import (
    CPU_PROVIDER,
    CUDA_PROVIDER,
    DEFAULT_DEVICE,
    DeviceError,
    DeviceOptions,
    autocast_dtype,
    cpu_has_bf16,
    cuda_contexts_note,
    describe_device,
    format_cuda_memory,
    is_device_error,
    onnx_providers,
    parse_device_spec,
    provider_note,
    resolve_device,
)
from tests.conftest import REPO
from tests.gcs.help_defaults import assert_help_states_defaults, help_lines

GPU = torch.cuda.is_available()
no_gpu_only = pytest.mark.skipif(GPU, reason="this machine has a CUDA device")


# ---------------------------------------------------------------- resolution


@pytest.mark.parametrize(
    ("spec", "count", "want"),
    [
        ("auto", 0, "cpu"),
        ("auto", 2, "cuda:0"),
        ("cpu", 0, "cpu"),
        ("cpu", 1, "cpu"),
        ("cuda", 1, "cuda:0"),
        ("CUDA:1", 2, "cuda:1"),
        (" cuda:0 ", 1, "cuda:0"),
    ],
)
def test_resolve_on_fake_machines(spec: str, count: int, want: str) -> None:
    dev = resolve_device(spec, cuda_count=count, torch_version="2.13.0+cu130", cuda_version="13.0")
    assert dev == torch.device(want)


def test_cuda_on_a_cpu_only_torch_build_says_so_in_one_line() -> None:
    with pytest.raises(DeviceError) as e:
        resolve_device("cuda", cuda_count=0, torch_version="2.13.0+cpu", cuda_version=None)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("--device cuda:") and "built without CUDA" in msg and "TORCH=cuda" in msg


def test_cuda_without_a_visible_gpu_says_so() -> None:
    with pytest.raises(DeviceError, match=r"CUDA 13.0\) sees no CUDA device"):
        resolve_device("cuda:0", cuda_count=0, torch_version="2.13.0", cuda_version="13.0")


def test_a_device_index_past_the_last_gpu_is_refused() -> None:
    with pytest.raises(DeviceError, match=r"sees 2 CUDA devices \(cuda:0..cuda:1\)"):
        resolve_device("cuda:2", cuda_count=2, torch_version="2.13.0", cuda_version="13.0")


@pytest.mark.parametrize("spec", ["gpu", "cpu:1", "auto:0", "cuda:x", ""])
def test_bad_specs(spec: str) -> None:
    with pytest.raises(DeviceError, match="expected auto, cpu, cuda or cuda:N"):
        parse_device_spec(spec)


@no_gpu_only
def test_this_machine_auto_is_the_cpu_and_cuda_is_refused() -> None:
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(DeviceError):
        resolve_device("cuda")
    assert describe_device(torch.device("cpu")).startswith("cpu (")


# ---------------------------------------------------------------- the programs


def _add_arguments(name: str) -> Callable[[argparse.ArgumentParser], None]:
    """The subcommand's own ``add_arguments`` (as ``python -m gcs`` builds it)."""
    add: Callable[[argparse.ArgumentParser], None] = importlib.import_module(
        f"gcs.commands.{COMMANDS[name][0]}"
    ).add_arguments
    return add


DEVICE_COMMANDS = ("fly", "eval", "train", "depth-train", "depth-distill", "depth-export")


@pytest.mark.parametrize("name", DEVICE_COMMANDS)
def test_every_torch_command_takes_device_with_the_default_its_help_states(name: str, tmp_path: Path) -> None:
    add = _add_arguments(name)
    assert assert_help_states_defaults(add, DeviceOptions) == 1  # "(default: auto: ...)"
    assert DeviceOptions().device == DEFAULT_DEVICE
    assert f"default: {DEFAULT_DEVICE}" in help_lines(add)["--device"]
    # Not given, it is the default; given, it lands in DeviceOptions.
    parser = argparse.ArgumentParser()
    add(parser)
    argv = [a.format(tmp=tmp_path) for a in CUDA_ARGV[name][1:] if a not in ("--device", "cuda")]
    assert DeviceOptions.from_args(parser.parse_args(argv)).device == DEFAULT_DEVICE
    assert DeviceOptions.from_args(parser.parse_args([*argv, "--device", "cuda:1"])).device == "cuda:1"


CUDA_ARGV = {
    "fly": ["fly", "--device", "cuda"],
    "eval": ["eval", "--device", "cuda", "--out", "{tmp}"],
    "train": ["train", "--device", "cuda", "--out", "{tmp}"],
    "depth-train": ["depth-train", "--device", "cuda", "--out", "{tmp}/s.safetensors"],
    "depth-distill": ["depth-distill", "{tmp}/none.mcap", "--device", "cuda"],
    "depth-export": ["depth-export", "--device", "cuda", "--out", "{tmp}/x.onnx"],
}


@no_gpu_only
@pytest.mark.parametrize("name", DEVICE_COMMANDS)
def test_device_cuda_without_a_gpu_exits_2_before_any_work(name: str, tmp_path: Path) -> None:
    argv = [a.format(tmp=tmp_path) for a in CUDA_ARGV[name]]
    assert main(argv) == 2
    # Nothing was written: the refusal came first.
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@no_gpu_only
def test_the_refusal_is_one_line_on_stderr() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "gcs", "fly", "--device", "cuda"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--device cuda: torch" in lines[0], r.stderr


# ---------------------------------------------------------------- precision


def test_autocast_dtype_per_device() -> None:
    assert autocast_dtype("cuda:0", None) == torch.float16
    assert autocast_dtype("cuda:0", True) == torch.bfloat16
    assert autocast_dtype("cuda:0", False) is None
    assert autocast_dtype("cpu", None) == (torch.bfloat16 if cpu_has_bf16() else None)
    # The trainer's bf16 trunk follows the same rule on a CPU: emulated bf16 is slower than fp32.
    from gcs.device import bf16_supported

    assert bf16_supported(torch.device("cpu")) == cpu_has_bf16()
    assert autocast_dtype("cpu", True) == torch.bfloat16
    assert autocast_dtype("cpu", False) is None


# ---------------------------------------------------------------- onnxruntime providers


def test_providers_from_fake_lists() -> None:
    gpu_build = ["TensorrtExecutionProvider", CUDA_PROVIDER, CPU_PROVIDER]
    cpu_build = ["AzureExecutionProvider", CPU_PROVIDER]
    assert onnx_providers(gpu_build, "cuda:1") == [(CUDA_PROVIDER, {"device_id": 1}), CPU_PROVIDER]
    assert onnx_providers(gpu_build, torch.device("cuda", 0)) == [
        (CUDA_PROVIDER, {"device_id": 0}),
        CPU_PROVIDER,
    ]
    assert onnx_providers(gpu_build, "cpu") == [CPU_PROVIDER]
    assert onnx_providers(cpu_build, "cuda:0") == [CPU_PROVIDER]
    note = provider_note(cpu_build, "cuda:0", [CPU_PROVIDER])
    assert "onnxruntime-gpu" in note and CPU_PROVIDER in note
    assert provider_note(gpu_build, "cuda:0", [CUDA_PROVIDER, CPU_PROVIDER]) == (
        f"onnxruntime providers {CUDA_PROVIDER}, {CPU_PROVIDER}"
    )


class _FakeSession:
    """Stands in for onnxruntime.InferenceSession: records the providers, answers like a depth model."""

    def __init__(self, path: str, so: Any, providers: list[Any]) -> None:
        self.asked = providers

    def get_inputs(self) -> list[Any]:
        return [argparse.Namespace(name="image", shape=[1, 3, 96, 128])]

    def get_outputs(self) -> list[Any]:
        return [argparse.Namespace(name="depth")]

    def get_modelmeta(self) -> Any:
        return argparse.Namespace(custom_metadata_map={})

    def get_providers(self) -> list[str]:
        return [p[0] if isinstance(p, tuple) else p for p in self.asked]

    def run(self, names: Any, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return [np.ones((1, 1, 48, 64), np.float32)]


@pytest.mark.parametrize(
    ("available", "device", "want"),
    [
        ([CUDA_PROVIDER, CPU_PROVIDER], "cuda:0", [CUDA_PROVIDER, CPU_PROVIDER]),
        ([CPU_PROVIDER], "cuda:0", [CPU_PROVIDER]),
        ([CUDA_PROVIDER, CPU_PROVIDER], "cpu", [CPU_PROVIDER]),
    ],
)
def test_onnx_backend_asks_onnxruntime_for_the_chosen_providers(
    available: list[str], device: str, want: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:  # fmt: skip
    import onnxruntime as ort

    from gcs.depth import make_backend

    model = tmp_path / "fake.onnx"
    model.write_bytes(b"not read: the session is a fake")
    monkeypatch.setattr(ort, "get_available_providers", lambda: list(available))
    monkeypatch.setattr(ort, "InferenceSession", _FakeSession)
    caplog.set_level("INFO")
    b = make_backend("onnx", model, device=device)
    assert b.providers == want  # type: ignore[attr-defined]
    assert f"onnxruntime providers {', '.join(want)}" in caplog.text
    assert b.estimate(np.zeros((96, 128, 3), np.uint8)).shape == (48, 64)


def test_the_real_onnxruntime_here_falls_back_to_the_cpu(tmp_path: Path) -> None:
    """This machine's onnxruntime has no CUDA provider: asked for cuda, the student runs on the CPU."""
    import onnxruntime as ort

    from gcs.depth.student import StudentMeta, StudentNet, save_student

    if CUDA_PROVIDER in ort.get_available_providers():
        pytest.skip("this onnxruntime has the CUDA provider")
    path = tmp_path / "s.safetensors"
    save_student(path, StudentNet(), StudentMeta())
    from gcs.depth import make_backend

    b = make_backend("student", path, engine="onnxruntime", device="cuda:0")
    assert b._session.get_providers() == [CPU_PROVIDER]  # type: ignore[attr-defined]


# ---------------------------------------------------------------- device failures, eval's CUDA contexts


def test_what_counts_as_a_device_error() -> None:
    assert is_device_error(RuntimeError("CUDA error: an illegal memory access was encountered"))
    assert is_device_error(torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"))
    assert is_device_error(RuntimeError("cuDNN error: CUDNN_STATUS_EXECUTION_FAILED"))
    assert not is_device_error(RuntimeError("mat1 and mat2 shapes cannot be multiplied (1x3 and 4x5)"))
    assert not is_device_error(ValueError("CUDA"))  # not a torch run-time failure


def test_cuda_contexts_note() -> None:
    assert cuda_contexts_note("cpu", 4, 10) is None
    assert cuda_contexts_note("cuda:0", 1, 10) == "cuda:0: 1 process, 1 CUDA context"
    assert cuda_contexts_note("cuda:0", 4, 1) == "cuda:0: 1 process, 1 CUDA context"
    note = cuda_contexts_note("cuda:0", 4, 3)
    assert note is not None and note.startswith(
        "cuda:0: 3 worker processes share this GPU, one CUDA context each"
    )


def test_cuda_memory_line() -> None:
    assert format_cuda_memory("cell 1/2 worker", {}) is None
    line = format_cuda_memory(
        "cell 1/2 worker",
        {
            "max_allocated_mib": 40.2,
            "max_reserved_mib": 64.0,
            "gpu_used_mib": 1530.0,
            "gpu_total_mib": 81559.0,
        },
    )
    assert line == (
        "cell 1/2 worker: CUDA peak 40 MiB allocated, 64 MiB reserved by this process (+ its context); "
        "GPU 1530 of 81559 MiB in use"
    )
