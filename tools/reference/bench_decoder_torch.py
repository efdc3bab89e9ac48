#!/usr/bin/env python3
"""CPU timing of the PyTorch reference decoder forward (uaor_ref.py) with UaOR off / entropy / all.

    python3 tools/reference/bench_decoder_torch.py                       # builds /tmp/vla-bench-llama8 once
    python3 tools/reference/bench_decoder_torch.py --dtype bf16 --iters 5
    python3 tools/reference/bench_decoder_torch.py --lens both           # also the author's full-sequence lens
    python3 tools/reference/bench_decoder_torch.py --checkpoint DIR      # any Llama-shaped HF checkpoint
    python3 tools/reference/bench_decoder_torch.py --device cuda:0       # on a GPU (timers wait for it)

Model: LlamaForCausalLM-shaped, 8 layers, d 1024, 8 heads / 8 kv heads, MLP 2752, vocab 32064 (seeded
random weights; ~335 MB in bf16, ~670 MB in f32 -- never written into the repo). Workload: one sequence of
N = 600 input embeddings, bidirectional mask, N_a = 56 action positions [N-57, N-1), N_o = 513 memory rows
[1, 514) of the inputs, alpha 0.05, top-256. Prints one JSON line per configuration (median seconds over
--iters runs after 2 warmups).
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
from uaor_ref import RefDecoder, UaorConfig, additive_mask, block_ids_for  # noqa: E402

import transformers  # noqa: E402
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402

transformers.logging.set_verbosity_error()

DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16}


def build_checkpoint(out: str, save_dtype: str, seed: int):
    torch.manual_seed(seed)
    cfg = LlamaConfig(
        vocab_size=32064,
        hidden_size=1024,
        intermediate_size=2752,
        num_hidden_layers=8,
        num_attention_heads=8,
        num_key_value_heads=8,
        max_position_embeddings=2048,
        rms_norm_eps=1e-6,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0},
        tie_word_embeddings=False,
        use_cache=False,
    )
    model = LlamaForCausalLM(cfg).to(DTYPES[save_dtype]).eval()
    os.makedirs(out, exist_ok=True)
    model.save_pretrained(out, safe_serialization=True)
    print(json.dumps({"built_checkpoint": out, "dtype": save_dtype, "seed": seed}), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/vla-bench-llama8", help="where to build the random checkpoint")
    ap.add_argument("--checkpoint", default=None, help="load this HF checkpoint instead of --out")
    ap.add_argument("--save-dtype", choices=list(DTYPES), default="bf16", help="dtype of a newly built checkpoint")
    ap.add_argument("--dtype", choices=list(DTYPES), default="f32", help="compute dtype")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--n", type=int, default=600, help="sequence length N")
    ap.add_argument("--n-actions", type=int, default=56)
    ap.add_argument("--n-memory", type=int, default=513)
    ap.add_argument("--gamma", type=float, default=0.8)
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--configs", default="off,entropy,all")
    ap.add_argument(
        "--lens",
        choices=["actions", "full", "both"],
        default="actions",
        help="actions: project only the N_a action rows; full: project all N rows then select (author's code)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", help="cpu or cuda:N: where the model and every tensor live")
    args = ap.parse_args()
    device, sync = setup_device(args.device)

    torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or args.out
    if args.checkpoint is None and not os.path.exists(os.path.join(ckpt, "config.json")):
        build_checkpoint(ckpt, args.save_dtype, args.seed)
    dtype = DTYPES[args.dtype]
    model = LlamaForCausalLM.from_pretrained(ckpt, dtype=dtype, attn_implementation="eager").eval()
    model.to(device)  # before RefDecoder, which keeps the RoPE inv_freq buffer
    ref = RefDecoder(model)
    cfg = model.config

    N = args.n
    g = torch.Generator().manual_seed(args.seed + 1)
    ids = torch.randint(0, cfg.vocab_size, (1, N), generator=g).to(device)  # drawn on the CPU: the same ids
    with torch.no_grad():
        x = model.model.embed_tokens(ids).to(dtype)
    mask = additive_mask(block_ids_for("bidirectional", 1, N, device=device), [N], dtype=dtype)
    actions = [list(range(N - args.n_actions - 1, N - 1))]
    mems = [x[0, 1 : 1 + args.n_memory].clone()]

    runs = []
    for c in args.configs.split(","):
        if c == "off":
            runs.append(("off", None, "actions"))
            continue
        ucfg = UaorConfig(gamma=args.gamma, alpha=args.alpha, trigger=c)
        lens_modes = ["actions", "full"] if args.lens == "both" else [args.lens]
        for lm in lens_modes:
            runs.append((c, ucfg, lm))

    base = None
    for name, ucfg, lm in runs:
        times = []
        out = None
        for i in range(args.warmup + args.iters):
            sync()
            t0 = time.perf_counter()
            out = ref.forward(x, mask, [N], uaor=ucfg, action_positions=actions, memories=mems, lens_mode=lm)
            sync()
            dt = time.perf_counter() - t0
            if i >= args.warmup:
                times.append(dt)
        med = statistics.median(times)
        if name == "off":
            base = med
        rec = {
            "config": name,
            "lens": lm if ucfg is not None else None,
            "dtype": args.dtype,
            "threads": args.threads,
            "device": str(device),
            "n": N,
            "n_actions": args.n_actions,
            "n_memory": args.n_memory,
            "layers": ref.L,
            "hidden": cfg.hidden_size,
            "vocab": cfg.vocab_size,
            "gamma": ucfg.gamma if ucfg else None,
            "alpha": ucfg.alpha if ucfg else None,
            "iters": args.iters,
            "median_s": round(med, 4),
            "min_s": round(min(times), 4),
            "injected_layers": int(out.injected.sum()) if out.injected is not None else 0,
            "overhead_vs_off": round(med / base - 1, 4) if base else None,
        }
        if out.entropy is not None:
            rec["entropy"] = [round(float(v), 3) for v in out.entropy[0]]
        print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
