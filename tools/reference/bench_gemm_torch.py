#!/usr/bin/env python3
"""PyTorch GEMM throughput at the shapes `vla-bench gemm` times (x [M, K] @ w [N, K]^T, a Linear).

    python3 tools/reference/bench_gemm_torch.py --dtype f32 --threads 2 --iters 5 --warmup 1

One JSON line per shape: {"config": "<M>x<K>x<N>", "median_s", "gflops", "device"}. `--checkpoint` and `--gamma`
are accepted (and ignored) so `vla-bench gemm --torch` can pass its shared flags. `--device cuda:N` runs the
GEMMs there (the operands drawn on the CPU, as on the CPU path, then moved) and waits for the GPU before each
timer read.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_device import setup_device  # noqa: E402

SHAPES = [(600, 4096, 4096), (56, 4096, 32000), (702, 1024, 2752), (56, 1024, 32064)]
DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtype", choices=list(DTYPES), default="f32")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--gamma", default=None)
    ap.add_argument("--device", default="cpu", help="cpu or cuda:N")
    args = ap.parse_args()
    device, sync = setup_device(args.device)
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    for m, k, n in SHAPES:
        x = torch.randn(m, k, generator=g).to(DTYPES[args.dtype]).to(device)
        w = torch.randn(n, k, generator=g).to(DTYPES[args.dtype]).to(device)
        times = []
        with torch.no_grad():
            for i in range(args.warmup + args.iters):
                sync()
                t0 = time.perf_counter()
                torch.nn.functional.linear(x, w)
                sync()
                if i >= args.warmup:
                    times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        print(
            json.dumps(
                {
                    "config": f"{m}x{k}x{n}",
                    "median_s": round(med, 6),
                    "gflops": round(2 * m * k * n / med / 1e9, 1),
                    "device": str(device),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
