#!/usr/bin/env python3
"""CPU timing of the π0 PyTorch reference (pi0_ref.Pi0Ref) on a checkpoint, for `vla-bench pi0 --torch`.

    python3 tools/reference/bench_pi0_torch.py --checkpoint /tmp/vla-serve-bench/pi0-bench --threads 2

Same workload as the Rust bench: base + left-wrist 224 px images (right wrist masked) drawn from the
same 64-bit LCG, an 8-dim state, 10 Euler steps from fixed noise. Prints one JSON line per UaOR
configuration (off / entropy at --gamma / all) with the medians of the prefix pass, the per-step
expert cost and the total. Weights are held in f32 (the reference computes in f32 only). `--device cuda:N`
holds them and runs every tensor on that GPU; each timer read then waits for the GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_device import setup_device  # noqa: E402
from cogact_ref import SeededNormal  # noqa: E402
from pi0_ref import Pi0Ref  # noqa: E402
from uaor_ref import UaorConfig  # noqa: E402

STEPS = 10
M = (1 << 64) - 1


def images():
    state = 7
    out = []
    for _ in range(2):
        data = bytearray(224 * 224 * 3)
        for i in range(len(data)):
            state = (state * 6364136223846793005 + 1442695040888963407) & M
            data[i] = state >> 56
        out.append(Image.frombytes("RGB", (224, 224), bytes(data)))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dtype", default="f32")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--gamma", type=float, default=0.8)
    ap.add_argument("--device", default="cpu", help="cpu or cuda:N")
    a = ap.parse_args()
    device, sync = setup_device(a.device)
    if a.dtype != "f32":
        print(f"note: the reference computes in f32 (asked {a.dtype})", file=sys.stderr)
    torch.set_num_threads(a.threads)
    ref = Pi0Ref(a.checkpoint, device=device)
    imgs = images()
    prompt = "put both the alphabet soup and the tomato sauce in the basket"
    state = ref.normalize_state([0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.02, -0.02])
    noise = torch.from_numpy(SeededNormal(0).normal(ref.H * ref.A).reshape(ref.H, ref.A)).to(device)
    configs = [("off", None), ("entropy", UaorConfig(gamma=a.gamma, alpha=0.05)), ("all", UaorConfig(trigger="all", alpha=0.05))]
    for name, cfg in configs:
        pre_t, step_t, tot_t = [], [], []
        injected = 0
        for i in range(a.warmup + a.iters):
            sync()
            t0 = time.perf_counter()
            pre = ref.prefix(imgs, prompt, cfg)
            sync()
            t1 = time.perf_counter()
            x = ref.sample(pre, state, noise, STEPS)
            ref.unnormalize(x)
            sync()
            t2 = time.perf_counter()
            if i >= a.warmup:
                pre_t.append(t1 - t0)
                step_t.append((t2 - t1) / STEPS)
                tot_t.append(t2 - t0)
            injected = sum(pre["injected"]) if cfg else 0
        print(json.dumps({"config": name, "median_s": statistics.median(tot_t), "prefix_s": statistics.median(pre_t),
                          "step_s": statistics.median(step_t), "injected_layers": injected, "threads": a.threads,
                          "entropy": pre["entropy"], "device": str(device)}), flush=True)


if __name__ == "__main__":
    main()
