#!/usr/bin/env python3
"""Generate the generic-decoder parity fixtures under tests/fixtures/decoder/.

    python3 tools/reference/decoder_fixtures.py            # regenerate everything
    python3 tools/reference/decoder_fixtures.py --check    # regenerate into a temp dir and compare

For each of llama / qwen2 / gemma: builds a tiny random HF model (transformers' own classes, f32), saves it
with save_pretrained (config.json + model.safetensors), reloads it, checks the reference forward in
uaor_ref.py against the HF forward, runs every case and writes cases.json + tensors.safetensors.
Deterministic: fixed seeds, one CPU thread. See README.md in this folder.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from uaor_ref import RefDecoder, UaorConfig, additive_mask, block_ids_for  # noqa: E402

import transformers  # noqa: E402
from transformers import (  # noqa: E402
    GemmaConfig,
    GemmaForCausalLM,
    LlamaConfig,
    LlamaForCausalLM,
    Qwen2Config,
    Qwen2ForCausalLM,
)

transformers.logging.set_verbosity_error()

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
OUT_DIR = os.path.join(REPO, "tests", "fixtures", "decoder")

# ---- shared case geometry --------------------------------------------------------------------------------------
B, S = 2, 16
VALID_LEN = [16, 12]
ACTION_POSITIONS = [list(range(9, 15)), list(range(6, 11))]
MEMORY_ROWS = [[1, 7], [1, 7]]
BLOCKS = [0] * 8 + [1] + [2] * 7
GAMMAS = [0.2, 0.5, 0.8]
ALPHAS = [0.05, 0.3]
MARGIN = 2e-3  # no recorded entropy may lie within this of any gamma used

# ---- model sizes (kept small: the whole folder must stay < 3 MB) ------------------------------------------------
HIDDEN = 40
LAYERS = 6
VOCAB = 384  # > 256 so that the top-256 truncation matters

COMMON = dict(
    vocab_size=VOCAB,
    hidden_size=HIDDEN,
    num_hidden_layers=LAYERS,
    num_attention_heads=4,
    max_position_embeddings=64,
    rms_norm_eps=1e-6,
    initializer_range=0.02,
    use_cache=False,
)


def make_config(arch: str):
    if arch == "llama":
        return LlamaConfig(
            **COMMON,
            intermediate_size=96,
            num_key_value_heads=2,
            hidden_act="silu",
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0},
            tie_word_embeddings=False,
            attention_bias=False,
            mlp_bias=False,
        )
    if arch == "qwen2":
        return Qwen2Config(
            **COMMON,
            intermediate_size=88,
            num_key_value_heads=2,
            hidden_act="silu",
            rope_parameters={"rope_type": "default", "rope_theta": 1000000.0},
            tie_word_embeddings=True,
            use_sliding_window=False,
        )
    if arch == "gemma":
        return GemmaConfig(
            **COMMON,
            intermediate_size=72,
            num_key_value_heads=1,
            head_dim=32,  # deliberately != hidden / heads (= 10)
            hidden_act="gelu_pytorch_tanh",
            hidden_activation="gelu_pytorch_tanh",  # the field real Gemma checkpoints carry
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0},
            tie_word_embeddings=True,
            attention_bias=False,
        )
    raise ValueError(arch)


MODEL_CLS = {"llama": LlamaForCausalLM, "qwen2": Qwen2ForCausalLM, "gemma": GemmaForCausalLM}

# per-arch knobs: (scale of LM head / tied embedding, scale of residual writers o_proj & down_proj)
KNOBS = {"llama": (13.0, 20.0), "qwen2": (13.5, 13.0), "gemma": (13.5, 100.0)}


@torch.no_grad()
def build_model(arch: str, seed: int):
    torch.manual_seed(seed)
    cfg = make_config(arch)
    cfg._attn_implementation = "eager"
    model = MODEL_CLS[arch](cfg).float().eval()
    head_scale, res_scale = KNOBS[arch]
    gen = torch.Generator().manual_seed(seed + 1000)

    def rn(*shape):
        return torch.randn(*shape, generator=gen)

    gemma = arch == "gemma"
    for mod in model.modules():
        if "RMSNorm" in type(mod).__name__:
            # Gemma stores w and applies (1 + w); Llama/Qwen2 apply w directly.
            mod.weight.copy_((0.0 if gemma else 1.0) + 0.2 * rn(*mod.weight.shape))
    for layer in model.model.layers:
        layer.self_attn.o_proj.weight.mul_(res_scale)
        layer.mlp.down_proj.weight.mul_(res_scale)
        for p in (layer.self_attn.q_proj, layer.self_attn.k_proj, layer.self_attn.v_proj):
            if p.bias is not None:
                p.bias.copy_(0.1 * rn(*p.bias.shape))
    model.lm_head.weight.mul_(head_scale)  # tied models: this is the embedding too
    if not cfg.tie_word_embeddings:
        # untied but correlated input embedding, so the logit lens is sharp on early layers
        model.model.embed_tokens.weight.copy_(model.lm_head.weight + 0.5 * model.lm_head.weight.std() * rn(VOCAB, HIDDEN))
    return model


def make_inputs(model, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed + 2000)
    ids = torch.randint(3, VOCAB, (B, S), generator=g)
    with torch.no_grad():
        # embed_tokens applies Gemma's sqrt(hidden) normalizer itself (GemmaTextScaledWordEmbedding), so this is
        # exactly the decoder input (HF hidden_states[0]).
        return model.model.embed_tokens(ids).float().contiguous()


def case_list():
    cases = []
    for kind in ("causal", "bidirectional", "block"):
        cases.append((f"{kind}_off", kind, None))
        cases.append((f"{kind}_none", kind, UaorConfig(gamma=0.5, alpha=0.05, trigger="none")))
        for gamma in GAMMAS:
            for alpha in ALPHAS:
                name = f"{kind}_entropy_g{round(gamma * 100):03d}_a{round(alpha * 100):03d}"
                cases.append((name, kind, UaorConfig(gamma=gamma, alpha=alpha, trigger="entropy")))
        cases.append((f"{kind}_all_a005", kind, UaorConfig(gamma=0.5, alpha=0.05, trigger="all")))
    c = "causal"
    cases += [
        ("causal_meanpool_g050_a030", c, UaorConfig(gamma=0.5, alpha=0.3, extractor="mean_pool")),
        ("causal_silu_g050_a030", c, UaorConfig(gamma=0.5, alpha=0.3, phi="silu")),
        ("causal_norescale_g050_a005", c, UaorConfig(gamma=0.5, alpha=0.05, rescale=False)),
        ("causal_latch_g020_a030", c, UaorConfig(gamma=0.2, alpha=0.3, latch=True)),
        ("causal_current_ffn_g050_a030", c, UaorConfig(gamma=0.5, alpha=0.3, location="current_ffn")),
        ("causal_next_attn_g050_a030", c, UaorConfig(gamma=0.5, alpha=0.3, location="next_attn")),
        # extras beyond the minimum list
        ("causal_window_g020_a030", c, UaorConfig(gamma=0.2, alpha=0.3, window=[1, 3])),
        ("causal_none_topk_full", c, UaorConfig(gamma=0.5, alpha=0.05, trigger="none", top_k=100000)),
    ]
    return cases


def memories_of(x: torch.Tensor):
    return [x[b, s:e].clone() for b, (s, e) in enumerate(MEMORY_ROWS)]


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / max(1.0, float(b.abs().max())))


@torch.no_grad()
def verify_against_hf(model, ref: RefDecoder, x: torch.Tensor, tol=1e-5) -> dict:
    """UaOR off: our layer-by-layer forward == HF's own forward, for all three mask kinds."""
    errs = {}
    L = ref.L
    captured = {}
    hook = model.model.layers[-1].register_forward_hook(lambda m, i, o: captured.__setitem__("last", o))
    try:
        for kind in ("causal", "bidirectional", "block"):
            bid = block_ids_for(kind, B, S, BLOCKS)
            mask = additive_mask(bid, VALID_LEN)
            mine = ref.forward(x, mask, VALID_LEN, keep_hidden=True, want_logits=True)
            hf_masks = [("4d", mask)]
            if kind == "causal":  # also HF's own causal + padding construction from a 2D mask
                am = (torch.arange(S)[None, :] < torch.tensor(VALID_LEN)[:, None]).long()
                hf_masks.append(("2d", am))
            for tag, am in hf_masks:
                o = model(inputs_embeds=x, attention_mask=am, output_hidden_states=True, use_cache=False)
                hs = o.hidden_states
                assert len(hs) == L + 1
                e = [rel_err(hs[0], x)]
                e += [rel_err(mine.hidden[l], hs[l + 1]) for l in range(L - 1)]
                e.append(rel_err(mine.hidden[L - 1], captured["last"]))
                e.append(rel_err(mine.final, hs[L]))  # HF ties hidden_states[-1] to the final-norm output
                e.append(rel_err(mine.logits, o.logits))
                errs[f"{kind}/{tag}"] = max(e)
                assert max(e) < tol, (kind, tag, e)
    finally:
        hook.remove()
    return errs


@torch.no_grad()
def run_cases(ref: RefDecoder, x: torch.Tensor):
    mems = memories_of(x)
    results = []
    for name, kind, ucfg in case_list():
        bid = block_ids_for(kind, B, S, BLOCKS)
        mask = additive_mask(bid, VALID_LEN)
        out = ref.forward(
            x,
            mask,
            VALID_LEN,
            uaor=ucfg,
            action_positions=ACTION_POSITIONS,
            memories=mems,
            keep_hidden=name.endswith("_off"),
            want_logits=(name == "causal_off"),
        )
        results.append((name, kind, bid, ucfg, out))
    return results


def check_results(arch: str, results, L: int) -> list[str]:
    """Returns a list of problems (empty = acceptable fixture set)."""
    problems = []
    by = {r[0]: r for r in results}
    for name, kind, bid, ucfg, out in results:
        if ucfg is None:
            continue
        ent = out.entropy
        if not torch.isfinite(ent).all() or not torch.isfinite(out.final).all():
            problems.append(f"{name}: non-finite")
        for g in GAMMAS:
            d = (ent - g).abs().min().item()
            if d < MARGIN:
                problems.append(f"{name}: entropy within {d:.1e} of gamma {g}")
        if ucfg.trigger == "none":
            # UaOR on but never firing must be bit-identical to off
            if not torch.equal(out.final, by[f"{kind}_off"][4].final):
                problems.append(f"{name}: none != off")
    # spread of the per-layer entropies
    ent = by["causal_none"][4].entropy
    if not (ent.min() < 0.3 and ent.max() > 0.8):
        problems.append(f"entropy spread too narrow: [{ent.min():.3f}, {ent.max():.3f}]")
    # some entropy case with partial triggering (some but not all eligible layers) in some sample
    partial = partial_cases(results, L)
    for g in ("020", "050", "080"):
        if not any(f"_entropy_g{g}_" in n for n in partial):
            problems.append(f"no partial triggering at gamma 0.{g[1:]}")
    # latch must actually suppress something
    lat = by["causal_latch_g020_a030"][4]
    suppressed = False
    for b in range(B):
        inj = lat.injected[b].tolist()
        if any(inj):
            first = inj.index(True)  # layer t = first trigger layer + 1
            if any(lat.entropy[b, l] > 0.2 for l in range(first, L - 1)):
                suppressed = True
    if not suppressed:
        problems.append("latch case does not suppress any later trigger")
    return problems


def partial_cases(results, L):
    names = []
    for name, kind, bid, ucfg, out in results:
        if ucfg is None or ucfg.trigger != "entropy":
            continue
        lo = 0 if ucfg.location == "current_ffn" else 1
        hi = L - 2 if ucfg.location == "current_ffn" else L - 1
        for b in range(B):
            k = sum(out.injected[b, lo : hi + 1].tolist())
            if 0 < k < hi - lo + 1:
                names.append(name)
                break
    return names


def write_arch(arch: str, out_root: str, seed_start: int, max_tries: int = 400) -> dict:
    d = os.path.join(out_root, arch)
    for seed in range(seed_start, seed_start + max_tries):
        model = build_model(arch, seed)
        x = make_inputs(model, seed)
        ref = RefDecoder(model)
        results = run_cases(ref, x)
        problems = check_results(arch, results, ref.L)
        if not problems:
            break
    else:
        raise SystemExit(f"{arch}: no acceptable seed in [{seed_start}, {seed_start + max_tries}): {problems}")

    # save, reload, and regenerate everything from the reloaded checkpoint
    if os.path.isdir(d):
        shutil.rmtree(d)
    os.makedirs(d)
    model.save_pretrained(d, safe_serialization=True)
    gc = os.path.join(d, "generation_config.json")
    if os.path.exists(gc):
        os.remove(gc)
    model = MODEL_CLS[arch].from_pretrained(d, torch_dtype=torch.float32, attn_implementation="eager").eval()
    ref = RefDecoder(model)
    x = make_inputs(model, seed)
    errs = verify_against_hf(model, ref, x)
    results = run_cases(ref, x)
    problems = check_results(arch, results, ref.L)
    assert not problems, problems

    tensors = {"inputs_embeds": x.contiguous()}
    cases_json = []
    for name, kind, bid, ucfg, out in results:
        tensors[f"{name}.final"] = out.final.contiguous()
        if ucfg is None:
            for l, h in enumerate(out.hidden):
                tensors[f"{name}.hidden.{l}"] = h.contiguous()
        if out.logits is not None:
            tensors[f"{name}.logits"] = out.logits.contiguous()
        cases_json.append(
            {
                "name": name,
                "mask": {"kind": kind, "block_ids": bid.tolist()},
                "uaor": None if ucfg is None else ucfg.to_json(),
                "expected": {
                    "entropy": None if out.entropy is None else [[float(v) for v in row] for row in out.entropy],
                    "injected": None if out.injected is None else out.injected.tolist(),
                },
            }
        )
    save_file(tensors, os.path.join(d, "tensors.safetensors"))
    doc = {
        "arch": arch,
        "seed": seed,
        "num_layers": ref.L,
        "batch": B,
        "seq_len": S,
        "valid_len": VALID_LEN,
        "action_positions": ACTION_POSITIONS,
        "memory_rows": MEMORY_ROWS,
        "cases": cases_json,
    }
    with open(os.path.join(d, "cases.json"), "w") as f:
        f.write(dump_json(doc))
    for fn in os.listdir(d):
        os.chmod(os.path.join(d, fn), 0o644)

    ent_none = [r for r in results if r[0] == "causal_none"][0][4].entropy
    all_ent = torch.cat([r[4].entropy.flatten() for r in results if r[4].entropy is not None])
    margin = min((all_ent - g).abs().min().item() for g in GAMMAS)
    cfgj = json.load(open(os.path.join(d, "config.json")))
    summary = {
        "arch": arch,
        "seed": seed,
        "hf_parity_max_rel_err": max(errs.values()),
        "causal_none_entropy": [[round(float(v), 4) for v in row] for row in ent_none],
        "entropy_range_all_cases": [round(float(all_ent.min()), 4), round(float(all_ent.max()), 4)],
        "min_distance_to_any_gamma": margin,
        "partial_trigger_cases": partial_cases(results, ref.L),
        "config": {
            k: cfgj.get(k)
            for k in (
                "model_type",
                "architectures",
                "hidden_size",
                "intermediate_size",
                "num_hidden_layers",
                "num_attention_heads",
                "num_key_value_heads",
                "head_dim",
                "hidden_act",
                "hidden_activation",
                "tie_word_embeddings",
                "attention_bias",
                "rope_parameters",
                "rope_theta",
                "rms_norm_eps",
                "vocab_size",
                "dtype",
                "torch_dtype",
            )
            if k in cfgj
        },
        "weights": sorted(load_file(os.path.join(d, "model.safetensors")).keys())[:3] + ["..."],
    }
    return summary


def dump_json(doc: dict) -> str:
    """Readable but compact: one top-level field per line, one case per line."""
    lines = []
    for k, v in doc.items():
        if k == "cases":
            body = ",\n".join("  " + json.dumps(c, separators=(",", ":")) for c in v)
            lines.append(f'"cases": [\n{body}\n]')
        else:
            lines.append(f"{json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=OUT_DIR)
    ap.add_argument("--check", action="store_true", help="regenerate into a temp dir and compare with --out")
    ap.add_argument("--arch", default="llama,qwen2,gemma")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    seeds = {"llama": 43, "qwen2": 193, "gemma": 211}  # first acceptable seeds (the search starts here)
    target = tempfile.mkdtemp() if args.check else args.out
    os.makedirs(target, exist_ok=True)
    for arch in args.arch.split(","):
        s = write_arch(arch, target, seeds[arch])
        print(json.dumps(s))
    total = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(target) for f in fs)
    print(f"total fixture bytes: {total}")
    assert total < 3 * 1024 * 1024, total
    if args.check:
        bad = 0
        for arch in args.arch.split(","):
            a = load_file(os.path.join(target, arch, "tensors.safetensors"))
            b = load_file(os.path.join(args.out, arch, "tensors.safetensors"))
            for k in a:
                if k not in b or not torch.allclose(a[k], b[k], atol=1e-6, rtol=1e-6):
                    print("mismatch", arch, k)
                    bad += 1
            if json.load(open(os.path.join(target, arch, "cases.json")))["cases"] != json.load(
                open(os.path.join(args.out, arch, "cases.json"))
            )["cases"]:
                print("cases.json differs", arch)
                bad += 1
        shutil.rmtree(target)
        print("check:", "OK" if bad == 0 else f"{bad} mismatches")
        sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
