#!/usr/bin/env python3
"""CPU timing of the PyTorch OpenVLA-OFT reference forward (openvla_oft_ref.py), UaOR off / entropy / all.

    vla-serve synth openvla-oft --size bench --out /tmp/oft-bench
    python3 tools/reference/bench_oft_torch.py --checkpoint /tmp/oft-bench --dtype f32 --iters 3 --warmup 1
    python3 tools/reference/bench_oft_torch.py --checkpoint /tmp/oft-bench --dtype bf16 --iters 3 --warmup 1
    python3 tools/reference/bench_oft_torch.py --checkpoint /tmp/oft-bench --device cuda:0   # on a GPU
    vla-serve synth openvla-oft --size 7b --out /tmp/oft-7b   # full size, ~15 GB of bf16
    python3 tools/reference/bench_oft_torch.py --checkpoint /tmp/oft-7b --dtype bf16 --iters 1 --warmup 0 --configs off,entropy,all

`vla-bench oft --torch` runs it as a child process with --checkpoint/--dtype/--threads/--iters/--warmup/
--gamma/--device and parses the JSON lines on stdout (everything else goes to stderr). With `--device cuda:N`
the modules and every tensor of the forward live on that GPU (the uint8 images are uploaded, then normalized
there), and every timer read waits for the GPU; `load_s` then includes the CUDA context start-up.
With `--lockstep` (what `bench oft --torch` uses) the timed rounds run one at a time on the caller's
signal, each right after the caller's own round of the same configurations, so that both sides see the
same machine speed; the caller then compares round by round.

Workload (the same observation as crates/vla-bench/src/oft.rs): 2 uint8 224x224 images from the same
seeded LCG (so the pixels are identical to the Rust benchmark's), the 8-D proprio
[0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.02, -0.02] and a LIBERO-spatial instruction. One timed forward is the
whole policy: pixels -> normalize -> DINOv2 + SigLIP -> projector, proprio projector, prompt tokens,
embeddings -> bidirectional LLM -> head rows -> L1 head -> un-normalized float64 actions [8, 7].

Configurations (one JSON line each):
- cold_start: `load_s` (checkpoint files -> reference modules in the compute dtype, like from_pretrained;
  imports excluded) + `first_forward_s` = `cold_start_s` (also written as `median_s`/`min_s`, so the Rust side
  can compare it like the other lines), with the process's peak RSS after the load and after the first
  forward (`peak_rss_after_load_mb`, `peak_rss_mb`; every config line has the peak so far);
- off: no UaOR; with per-stage medians `stages` {vision_projector_s (includes the cheap pixel normalization,
  proprio projector, tokenization and embedding, i.e. `build_inputs`), llm_s, head_s (head + un-normalize)};
- entropy: trigger entropy, gamma --gamma, alpha --alpha, top-256, Action Entropy over the 56 placeholders,
  lens on those rows only;
- all: trigger all, alpha --alpha;
- entropy_full_lens: as `entropy`, but the lens projects every sequence position through the LM head and then
  selects the action rows (the UaOR author's way; same entropies, more work).

Every timed forward is checked: actions, normalized actions and entropies must be finite (exit status 2
otherwise, after all lines are printed), and the first forward of each configuration runs through
`OpenVLAOFTRef.predict` itself, whose actions the staged forward must reproduce bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import transformers  # noqa: E402,F401  (imported up front so load_s excludes import time)
import timm  # noqa: E402,F401
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast  # noqa: E402,F401

from bench_device import setup_device  # noqa: E402
from openvla_oft_ref import OpenVLAOFTRef, unnormalize_actions  # noqa: E402
from uaor_ref import UaorConfig, additive_mask, block_ids_for  # noqa: E402

transformers.logging.set_verbosity_error()

DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16, "f16": torch.float16}
DEFAULT_INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"
DEFAULT_PROPRIO = [0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.02, -0.02]
CONFIGS = ["off", "entropy", "all", "entropy_full_lens"]


def lcg_images(seed: int, n: int = 2, size: int = 224) -> list[np.ndarray]:
    """The Rust benchmark's images: state = state * 6364136223846793005 + 1442695040888963407 (mod 2^64),
    byte = state >> 56, HWC row-major, one image after the other from one stream."""
    mask = (1 << 64) - 1
    state = seed
    out = []
    for _ in range(n):
        buf = bytearray(size * size * 3)
        for i in range(len(buf)):
            state = (state * 6364136223846793005 + 1442695040888963407) & mask
            buf[i] = state >> 56
        out.append(np.frombuffer(bytes(buf), dtype=np.uint8).reshape(size, size, 3))
    return out


def peak_rss_mb() -> float:
    """This process's peak resident set so far (Linux reports ru_maxrss in kB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def _no_sync():
    pass


@torch.no_grad()
def staged_forward(ref: OpenVLAOFTRef, obs: dict, uaor: UaorConfig | None, lens_mode: str, sync=_no_sync):
    """`OpenVLAOFTRef.predict` split into timed stages (the same calls, in the same order). `sync()` runs
    before each timer read (waits for the GPU; nothing on the CPU)."""
    sync()
    t0 = time.perf_counter()
    inp = ref.build_inputs(obs["images"], obs["proprio"], obs["instruction"])
    x, L = inp["inputs_embeds"], inp["L"]
    sync()
    t1 = time.perf_counter()
    mask = additive_mask(block_ids_for("bidirectional", 1, L, device=x.device), [L], dtype=x.dtype)
    e0, e1 = inp["entropy_positions"]
    m0, m1 = inp["memory_rows"]
    out = ref.dec.forward(
        x,
        mask,
        [L],
        uaor=uaor,
        action_positions=[list(range(e0, e1))],
        memories=[x[0, m0:m1].clone()],
        lens_mode=lens_mode,
    )
    sync()
    t2 = time.perf_counter()
    h0, h1 = inp["head_positions"]
    na = ref.action_head.predict_action(out.final[:, h0:h1])[0].float().cpu().numpy()
    actions = unnormalize_actions(na, ref.action_stats)
    sync()
    t3 = time.perf_counter()
    res = {
        "L": L,
        "normalized_actions": na,
        "actions": actions,
        "entropy": None if out.entropy is None else out.entropy[0].tolist(),
        "injected": None if out.injected is None else out.injected[0].tolist(),
    }
    stages = {"vision_projector_s": t1 - t0, "llm_s": t2 - t1, "head_s": t3 - t2}
    return res, t3 - t0, stages


def finite(res: dict) -> bool:
    ok = bool(np.isfinite(res["actions"]).all() and np.isfinite(res["normalized_actions"]).all())
    if res["entropy"] is not None:
        ok = ok and bool(np.isfinite(res["entropy"]).all())
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="an OpenVLA-OFT checkpoint dir (e.g. vla-serve synth output)")
    ap.add_argument("--dtype", choices=list(DTYPES), default="f32", help="compute dtype")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--gamma", type=float, default=0.8)
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--instruction", default=DEFAULT_INSTRUCTION)
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated subset of {CONFIGS}")
    ap.add_argument("--seed", type=int, default=7, help="LCG seed of the images (7 = the Rust benchmark's)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda:N: where the modules and every tensor live")
    ap.add_argument(
        "--lockstep",
        action="store_true",
        help="after the warm-up print {\"ready\": true}, then time one forward of every config per "
        "`go` line read on stdin, printing {\"round\": i, \"times\": {config: s}} each; EOF ends the rounds "
        "(--iters is ignored). A caller interleaves its own rounds with these, so that a drift of the "
        "machine's speed hits both sides alike",
    )
    args = ap.parse_args()
    device, sync = setup_device(args.device)
    configs = [c for c in args.configs.split(",") if c]
    assert all(c in CONFIGS for c in configs), configs
    assert args.iters >= 1 and args.warmup >= 0

    torch.set_num_threads(args.threads)
    dtype = DTYPES[args.dtype]
    obs = {"images": lcg_images(args.seed), "proprio": DEFAULT_PROPRIO, "instruction": args.instruction}
    common = {"dtype": args.dtype, "threads": args.threads, "device": str(device)}
    all_finite = True

    # --- cold start: load + first forward (UaOR off)
    t0 = time.perf_counter()
    ref = OpenVLAOFTRef(args.checkpoint, dtype=dtype, device=device)
    sync()
    load_s = time.perf_counter() - t0
    peak_after_load = peak_rss_mb()
    first = ref.predict(obs["images"], obs["proprio"], obs["instruction"])
    sync()
    cold_s = time.perf_counter() - t0
    ok = finite(first)
    all_finite &= ok
    print(
        json.dumps(
            {
                "config": "cold_start",
                **common,
                "median_s": round(cold_s, 4),
                "min_s": round(cold_s, 4),
                "iters": 1,
                "load_s": round(load_s, 4),
                "first_forward_s": round(cold_s - load_s, 4),
                "cold_start_s": round(cold_s, 4),
                "seq_len": first["L"],
                "finite": ok,
                "peak_rss_after_load_mb": peak_after_load,
                "peak_rss_mb": peak_rss_mb(),
            }
        ),
        flush=True,
    )

    def uaor_of(name):
        if name == "off":
            return None, "actions"
        if name == "all":
            return UaorConfig(gamma=args.gamma, alpha=args.alpha, trigger="all"), "actions"
        ucfg = UaorConfig(gamma=args.gamma, alpha=args.alpha, trigger="entropy")
        return ucfg, "full" if name == "entropy_full_lens" else "actions"

    # per config: its settings, the reference's own answer, times, stages, the last result
    runs = {}

    def timed(name, keep):
        nonlocal all_finite
        r = runs[name]
        res, dt, st = staged_forward(ref, obs, r["ucfg"], r["lens"], sync)
        ok = finite(res)
        all_finite &= ok
        if not ok:
            print(f"{name}: non-finite output", file=sys.stderr)
        r["res"] = res
        if keep:
            r["times"].append(dt)
            r["stages"].append(st)
        return dt

    for name in configs:
        ucfg, lens = uaor_of(name)
        # the reference's own predict, once (doubles as the first warmup); the staged forward must match it
        want = ref.predict(obs["images"], obs["proprio"], obs["instruction"], uaor=ucfg, lens_mode=lens)
        runs[name] = {"ucfg": ucfg, "lens": lens, "want": want, "times": [], "stages": [], "res": None}
        for _ in range(max(args.warmup - 1, 0)):
            timed(name, False)
        if not args.lockstep:
            for _ in range(args.iters):
                timed(name, True)

    if args.lockstep:
        print(json.dumps({"ready": True}), flush=True)
        for i, line in enumerate(sys.stdin):
            if line.strip() != "go":
                break
            print(json.dumps({"round": i, "times": {name: round(timed(name, True), 4) for name in configs}}), flush=True)

    base = None
    for name in configs:
        r = runs[name]
        res, times, stages, ucfg, lens = r["res"], r["times"], r["stages"], r["ucfg"], r["lens"]
        if not times:
            continue
        assert np.array_equal(res["actions"], r["want"]["actions"]), f"{name}: staged forward != OpenVLAOFTRef.predict"
        assert res["injected"] == r["want"]["injected"], name

        med = statistics.median(times)
        if name == "off":
            base = med
        rec = {
            "config": name,
            **common,
            "median_s": round(med, 4),
            "min_s": round(min(times), 4),
            "iters": len(times),
            "injected_layers": int(sum(res["injected"])) if res["injected"] is not None else 0,
            "seq_len": res["L"],
            "layers": ref.dec.L,
            "gamma": ucfg.gamma if ucfg is not None and ucfg.trigger == "entropy" else None,
            "alpha": ucfg.alpha if ucfg is not None else None,
            "lens": lens if ucfg is not None else None,
            "overhead_vs_off": round(med / base - 1, 4) if base else None,
            "finite": finite(res),
            "action0": [round(float(v), 5) for v in res["actions"][0]],
            "peak_rss_mb": peak_rss_mb(),
        }
        if res["entropy"] is not None:
            rec["entropy"] = [round(float(v), 4) for v in res["entropy"]]
        if name == "off":
            rec["stages"] = {k: round(statistics.median(s[k] for s in stages), 4) for k in stages[0]}
        print(json.dumps(rec), flush=True)

    if not all_finite:
        print("non-finite reference outputs", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
