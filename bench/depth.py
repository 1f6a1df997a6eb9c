"""Per-frame latency of the depth backends on this CPU (preprocessing included), as a table.

    .venv/bin/python bench/depth.py [--iters 60] [--da-iters 12] [--threads 1 2] [--sizes 126 252]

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iters", type=int, default=60, help="timed frames per student row")
    ap.add_argument("--da-iters", type=int, default=12, help="timed frames per depth-anything row")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to try")
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[126, 252], help="depth-anything input short sides"
    )
    ap.add_argument("--no-da", action="store_true", help="skip depth-anything")
    args = ap.parse_args()

    from gcs.depth import make_backend
    from gcs.depth.anything import cpu_has_bf16, save_random_model
    from gcs.depth.da_keys import v2_small_config_dict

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
    print(
        f"\nCPU: {os.cpu_count()} logical CPUs, bf16 instructions: {cpu_has_bf16()}, "
        f"load average at start {load:.2f}"
    )
    print("| backend | engine | frame | net input | threads | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]:.2f} | {r[6]:.2f} |")


if __name__ == "__main__":
    main()
