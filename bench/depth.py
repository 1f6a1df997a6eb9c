"""Per-frame latency of the depth backends on this CPU and GPU (preprocessing included), as a table.

    .venv/bin/python bench/depth.py [--iters 60] [--da-iters 12] [--threads 1 2] [--sizes 126 252]
    .venv/bin/python bench/depth.py --device cuda:1     # which GPU (default auto: the first, if any)

With a CUDA device (``--device``, default ``auto``) the student and Depth Anything also run there
(fp32 and the reduced precision auto picks: fp16 autocast), Depth Anything at 518 px too; without
one the CUDA rows are skipped and the table says so.

- ``student``: the shipped weights, a 320x240 frame (the simulator stream's size) and a
  960x720 one (the Tello's), torch eager and ``engine="onnxruntime"``.
- ``depth-anything``: V2-Small's architecture with random weights (same compute as the real
  one: 24.8 M parameters), built through the real loading code from a temporary directory, at
  two input short sides, fp32 and bf16 autocast.
The machine may be shared: the table says so with the load average measured at the start.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch


def measure(
    fn: Callable[[np.ndarray], np.ndarray], frame: np.ndarray, iters: int, warmup: int
) -> tuple[float, float]:
    for _ in range(warmup):
        fn(frame)
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn(frame)
        ts.append(1e3 * (time.perf_counter() - t0))
    return float(np.percentile(ts, 50)), float(np.percentile(ts, 99))


def cuda_rows(
    rows: list[tuple[str, str, str, str, int, float, float]],
    gpu: torch.device,
    small: np.ndarray,
    big: np.ndarray,
    da_dir: Path | None,
    args: argparse.Namespace,
) -> None:
    """The same backends on ``gpu``; every call synchronises (estimate returns host memory)."""
    from gcs.depth import make_backend

    dev = str(gpu)
    for amp in (None, "fp16"):
        st = make_backend("student", device=gpu, amp=amp)
        for name, frame in (("320x240", small), ("960x720", big)):
            p50, p99 = measure(st.estimate, frame, args.iters, 10)
            rows.append(("student", f"{dev} {amp or 'fp32'}", name, "128x96", 0, p50, p99))
    if da_dir is None:
        return
    for size in sorted({*args.sizes, 518}):
        for bf16 in (False, None):
            da = make_backend("depth-anything", da_dir, input_size=size, bf16=bf16, device=gpu)
            h, w = da.input_hw(720, 960)  # type: ignore[attr-defined]
            p50, p99 = measure(da.estimate, big, 4 * args.da_iters, 3)
            prec = f"{dev} {'fp32' if bf16 is False else 'fp16 autocast'}"
            rows.append(("depth-anything V2-S", prec, "960x720", f"{w}x{h}", 0, p50, p99))


def main() -> None:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--iters", type=int, default=60, help="timed frames per student row")
    ap.add_argument("--da-iters", type=int, default=12, help="timed frames per depth-anything row")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to try")
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[126, 252], help="depth-anything input short sides"
    )
    ap.add_argument("--no-da", action="store_true", help="skip depth-anything")
    ap.add_argument("--device", default="auto", help="the GPU for the CUDA rows (default: auto)")
    args = ap.parse_args()

    from gcs.depth import make_backend
    from gcs.depth.anything import cpu_has_bf16, save_random_model
    from gcs.depth.da_keys import v2_small_config_dict
    from gcs.device import describe_device, resolve_device

    gpu = resolve_device(args.device)

    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    big = rng.integers(0, 256, (720, 960, 3), dtype=np.uint8)
    load = os.getloadavg()[0]
    rows: list[tuple[str, str, str, str, int, float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for th in args.threads:
            torch.set_num_threads(th)
            st = make_backend("student")
            for name, frame in (("320x240", small), ("960x720", big)):
                p50, p99 = measure(st.estimate, frame, args.iters, 10)
                rows.append(("student", "torch fp32", name, "128x96", th, p50, p99))
            ox = make_backend("student", engine="onnxruntime", threads=th)
            for name, frame in (("320x240", small), ("960x720", big)):
                p50, p99 = measure(ox.estimate, frame, args.iters, 10)
                rows.append(("student", "onnxruntime fp32", name, "128x96", th, p50, p99))
        if not args.no_da:
            d = Path(tmp) / "da-v2-small-random"
            save_random_model(d, v2_small_config_dict())
            for th in args.threads:
                torch.set_num_threads(th)
                for size in args.sizes:
                    for bf16 in (False, True):
                        da = make_backend("depth-anything", d, input_size=size, bf16=bf16)
                        h, w = da.input_hw(240, 320)  # type: ignore[attr-defined]
                        p50, p99 = measure(da.estimate, small, args.da_iters, 2)
                        prec = "torch bf16 autocast" if bf16 else "torch fp32"
                        rows.append(("depth-anything V2-S", prec, "320x240", f"{w}x{h}", th, p50, p99))
        if gpu.type == "cuda":
            cuda_rows(rows, gpu, small, big, None if args.no_da else Path(tmp) / "da-v2-small-random", args)
    print(
        f"\nCPU: {os.cpu_count()} logical CPUs, bf16 instructions: {cpu_has_bf16()}, "
        f"load average at start {load:.2f}"
    )
    print(f"device: {describe_device(gpu)}" if gpu.type == "cuda" else "no CUDA device: CUDA rows skipped")
    print("| backend | engine | frame | net input | threads | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4] or '-'} | {r[5]:.2f} | {r[6]:.2f} |")


if __name__ == "__main__":
    main()
