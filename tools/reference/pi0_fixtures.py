#!/usr/bin/env python3
"""Generate the π0 parity fixtures under tests/fixtures/pi0/.

    python3 tools/reference/pi0_fixtures.py           # rewrites tests/fixtures/pi0/ (~20 s)

Writes
- tiny/: a tiny random π0 checkpoint in openpi's PyTorch-converter layout: model.safetensors with
  `paligemma_with_expert.*` + the head names, bf16 except the fp32 set of the spec (vision patch /
  position embeddings, every RMSNorm weight), the tied LM matrix stored once as
  `paligemma.lm_head.weight` (embed_tokens dropped, as the converter's save does) and an unused
  `gemma_expert.lm_head.weight`; config.json with the variant names and the size fields of
  checkpoint-extensions.md §π0; assets/libero/norm_stats.json; a Gemma-style tokenizer.json
  (Replace " " -> "▁", BPE trained here, <bos> post-processor);
- obs{0,1}_*.png camera images (some not 224 px, so resize-with-pad matters), obs{i}_noise.npy
  (float32 [50, 32], what `predict --noise` reads);
- expected.json: prompt ids, positions, per case actions / normalized actions / entropies /
  decisions; expected.safetensors: the prefix pass's final-normed hidden states (UaOR off) and
  the fixed noise.

Everything comes from pi0_ref.Pi0Ref on the files written (checkpoint first, then reloaded).
Deterministic: fixed seeds, one thread.
"""

from __future__ import annotations

import json
import os
import string
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import Tokenizer, models, pre_tokenizers, processors, trainers

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pi0_ref import LM, ROOT, Pi0Ref  # noqa: E402
from uaor_ref import UaorConfig  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../tests/fixtures/pi0")
SPECIALS = ["<pad>", "<eos>", "<bos>", "<unk>"]
INSTRUCTIONS = ["put the bowl on the plate", "pick up the black bowl next to the cookie box and place it on the plate"]
VISION = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, patch_size=14,
              image_size=224, layer_norm_eps=1e-6, hidden_act="gelu_pytorch_tanh")
VARIANTS = {
    "tiny_vlm": dict(width=64, depth=4, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16),
    "tiny_expert": dict(width=32, depth=4, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16),
}
VOCAB = 320
A, H = 32, 50
EMBED_STD = 0.25  # tied matrix: keeps the logit spread (and Action Entropy) mid-range
FP32 = ("patch_embedding", "position_embedding", "input_layernorm", "post_attention_layernorm", "model.norm")


def tokenizer(path: str) -> None:
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    # Gemma's own tokenizer.json has a normalizer Replace(" ", "▁") and no pre-tokenizer; the
    # Metaspace split (no prepended "▁") gives the same pieces and keeps training within words.
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="never", split=True)
    alphabet = list(string.ascii_letters + string.digits + string.punctuation) + ["\u2581", "\n"]
    trainer = trainers.BpeTrainer(vocab_size=160, special_tokens=SPECIALS, initial_alphabet=alphabet, show_progress=False)
    corpus = INSTRUCTIONS + ["open the top drawer and put the bowl inside", "turn on the stove", "put both the alphabet soup and the tomato sauce in the basket"]
    tok.train_from_iterator(corpus * 4, trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", tok.token_to_id("<bos>"))])
    assert tok.token_to_id("<pad>") == 0 and tok.token_to_id("<bos>") == 2
    assert tok.get_vocab_size() <= VOCAB
    tok.save(path)


def weights(gen: torch.Generator) -> dict:
    v, e = VARIANTS["tiny_vlm"], VARIANTS["tiny_expert"]
    sd = {}

    def lin(name, inp, out, bias=True, scale=1.0):
        sd[name + ".weight"] = torch.randn(out, inp, generator=gen) * scale / inp**0.5
        if bias:
            sd[name + ".bias"] = torch.randn(out, generator=gen) * 0.02

    def norm(name, size, gemma):
        sd[name + ".weight"] = (0.2 if gemma else 0.1) * torch.randn(size, generator=gen) + (0.0 if gemma else 1.0)
        if not gemma:
            sd[name + ".bias"] = torch.randn(size, generator=gen) * 0.02

    vp = ROOT + "paligemma.model.vision_tower.vision_model."
    d, p = VISION["hidden_size"], VISION["patch_size"]
    sd[vp + "embeddings.patch_embedding.weight"] = torch.randn(d, 3, p, p, generator=gen) / (3 * p * p) ** 0.5
    sd[vp + "embeddings.patch_embedding.bias"] = torch.randn(d, generator=gen) * 0.02
    sd[vp + "embeddings.position_embedding.weight"] = torch.randn((VISION["image_size"] // p) ** 2, d, generator=gen) * 0.5
    for l in range(VISION["num_hidden_layers"]):
        b = f"{vp}encoder.layers.{l}."
        norm(b + "layer_norm1", d, False)
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            lin(b + "self_attn." + n, d, d)
        norm(b + "layer_norm2", d, False)
        lin(b + "mlp.fc1", d, VISION["intermediate_size"])
        lin(b + "mlp.fc2", VISION["intermediate_size"], d)
    norm(vp + "post_layernorm", d, False)
    lin(ROOT + "paligemma.model.multi_modal_projector.linear", d, v["width"])

    def tower(prefix, c, scale_out):
        w, hd = c["width"], c["head_dim"]
        for l in range(c["depth"]):
            b = f"{prefix}layers.{l}."
            norm(b + "input_layernorm", w, True)
            lin(b + "self_attn.q_proj", w, c["num_heads"] * hd, bias=False, scale=1.5)
            lin(b + "self_attn.k_proj", w, c["num_kv_heads"] * hd, bias=False, scale=1.5)
            lin(b + "self_attn.v_proj", w, c["num_kv_heads"] * hd, bias=False)
            lin(b + "self_attn.o_proj", c["num_heads"] * hd, w, bias=False, scale=scale_out[l])
            norm(b + "post_attention_layernorm", w, True)
            lin(b + "mlp.gate_proj", w, c["mlp_dim"], bias=False)
            lin(b + "mlp.up_proj", w, c["mlp_dim"], bias=False)
            lin(b + "mlp.down_proj", c["mlp_dim"], w, bias=False, scale=scale_out[l])
        norm(prefix + "norm", w, True)

    # Growing residual writers spread the per-layer entropies (the lens sharpens or blurs with depth).
    tower(LM, v, [1.0, 3.5, 2.0, 3.0])
    tower(ROOT + "gemma_expert.model.", e, [1.0] * e["depth"])
    sd[ROOT + "paligemma.lm_head.weight"] = torch.randn(VOCAB, v["width"], generator=gen) * EMBED_STD
    sd[ROOT + "gemma_expert.lm_head.weight"] = torch.randn(VOCAB, e["width"], generator=gen) * EMBED_STD
    ew = e["width"]
    lin("state_proj", A, ew)
    lin("action_in_proj", A, ew)
    lin("action_time_mlp_in", 2 * ew, ew)
    lin("action_time_mlp_out", ew, ew)
    lin("action_out_proj", ew, A)
    return {k: (t if any(s in k for s in FP32) else t.to(torch.bfloat16)).contiguous() for k, t in sd.items()}


def checkpoint(d: str) -> None:
    os.makedirs(os.path.join(d, "assets", "libero"), exist_ok=True)
    tokenizer(os.path.join(d, "tokenizer.json"))
    gen = torch.Generator().manual_seed(20)
    sd = weights(gen)
    assert LM + "embed_tokens.weight" not in sd
    save_file(sd, os.path.join(d, "model.safetensors"), metadata={"format": "pt"})
    cfg = {"action_dim": A, "action_horizon": H, "paligemma_variant": "tiny_vlm", "action_expert_variant": "tiny_expert",
           "precision": "bfloat16", "variants": VARIANTS, "vision_config": VISION, "vocab_size": VOCAB,
           "rms_norm_eps": 1e-6, "rope_theta": 10000.0, "max_token_len": 24, "asset_id": "libero", "output_action_dim": 7}
    json.dump(cfg, open(os.path.join(d, "config.json"), "w"), indent=2)
    rng = np.random.default_rng(5)
    stats = {"state": {"mean": rng.normal(0, 0.5, 8), "std": np.abs(rng.normal(0.4, 0.1, 8)) + 0.05},
             "actions": {"mean": rng.normal(0, 0.1, 7), "std": np.abs(rng.normal(0.3, 0.1, 7)) + 0.05}}
    for s in stats.values():
        s["q01"], s["q99"] = s["mean"] - 2 * s["std"], s["mean"] + 2 * s["std"]
    out = {"norm_stats": {k: {f: [round(float(x), 6) for x in a] for f, a in s.items()} for k, s in stats.items()}}
    json.dump(out, open(os.path.join(d, "assets", "libero", "norm_stats.json"), "w"), indent=1)


def image(rng, w, h):
    y, x = np.mgrid[0:h, 0:w] / max(w, h)
    chans = [np.sin(7 * x * rng.uniform(0.5, 2) + rng.uniform(0, 6)) * np.cos(6 * y * rng.uniform(0.5, 2)) for _ in range(3)]
    arr = (np.stack(chans, -1) * 0.45 + 0.5) * 255 + rng.normal(0, 2, (h, w, 3))
    return Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8))


def case(name, out, uaor=None, noise="fixed", steps=10):
    pre = out["pre"]
    return {"name": name, "uaor": uaor.to_json() if uaor else None, "noise": noise, "steps": steps,
            "actions": out["actions"].tolist(),
            "entropy": pre["entropy"], "injected": pre["injected"]}


def margin(out, gamma):
    return min(abs(u - gamma) for u in out["pre"]["entropy"][:-1])


def main():
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    tiny = os.path.join(OUT, "tiny")
    checkpoint(tiny)
    ref = Pi0Ref(tiny)
    rng = np.random.default_rng(12)
    # 224 px passes through; the others are resized with padding (down, up, both aspects).
    sizes = [[(224, 224), (256, 192)], [(96, 128), (160, 120), (112, 112)]]  # obs0: right wrist masked
    tensors, observations = {}, []
    for i, (instr, cams) in enumerate(zip(INSTRUCTIONS, sizes)):
        files = []
        for k, (w, h) in enumerate(cams):
            img = image(rng, w, h)
            name = f"obs{i}_cam{k}.png"
            img.save(os.path.join(OUT, name))
            files.append(name)
        images = [Image.open(os.path.join(OUT, f)) for f in files]
        state = (ref.state_mean + ref.state_std * rng.normal(0, 1.5, 8)).round(4).tolist()
        noise = rng.normal(0, 1, (H, A)).astype(np.float32)
        np.save(os.path.join(OUT, f"obs{i}_noise.npy"), noise)
        tensors[f"obs{i}.noise"] = torch.from_numpy(noise)
        args = (images, instr, state)
        off = ref.predict(*args, noise=noise)
        tensors[f"obs{i}.hidden"] = off["pre"]["hidden"].contiguous()
        tensors[f"obs{i}.normalized"] = off["normalized"].contiguous()
        # The cached path against the joint (training-style) forward, at t = 1 and t = 0.4.
        for t in (1.0, 0.4):
            tt = torch.tensor(t, dtype=torch.float32)
            cached = ref.velocity(off["pre"], ref.normalize_state(state), torch.from_numpy(noise), tt)
            joint = ref.joint_velocity(images, instr, ref.normalize_state(state), torch.from_numpy(noise), tt)
            err = float((cached - joint).abs().max() / joint.abs().max())
            assert err < 1e-5, f"cached vs joint velocity: {err}"
        cases = [case("off", off)]
        none_cfg = UaorConfig(trigger="none", alpha=0.05)
        none = ref.predict(*args, noise=noise, uaor=none_cfg)
        assert np.array_equal(none["actions"], off["actions"]), "trigger none must equal off"
        cases.append(case("none", none, none_cfg))
        ents = sorted(none["pre"]["entropy"][:-1])
        picked = None
        for lo, hi in zip(ents, ents[1:]):  # a gamma between two entropies: partial triggering
            gamma = round((lo + hi) / 2, 4)
            cfg = UaorConfig(gamma=gamma, alpha=0.05)
            out = ref.predict(*args, noise=noise, uaor=cfg)
            inj = out["pre"]["injected"]
            # An injection into the last layer cannot reach the cache (its K/V precede its FFN):
            # ask for one that does.
            if margin(out, gamma) > 2e-3 and 0 < sum(inj) < len(inj) - 1 and any(inj[:-1]):
                picked = (cfg, out)
                break
        assert picked, f"no partial gamma with a safe margin: {none['pre']['entropy']}"
        assert np.abs(picked[1]["actions"] - off["actions"]).max() > 1e-4, "the injection must move the actions"
        cases.append(case("entropy_partial", picked[1], picked[0]))
        all_cfg = UaorConfig(trigger="all", alpha=0.05)
        cases.append(case("all", ref.predict(*args, noise=noise, uaor=all_cfg), all_cfg))
        never = UaorConfig(gamma=1.0, alpha=0.05)
        nv = ref.predict(*args, noise=noise, uaor=never)
        assert np.array_equal(nv["actions"], off["actions"])
        cases.append(case("never_fires", nv, never))
        cases.append(case("seed7", ref.predict(*args, seed=7), noise={"seed": 7}))
        cases.append(case("steps5", ref.predict(*args, noise=noise, steps=5), steps=5))
        pre = off["pre"]
        observations.append({"images": files, "instruction": instr, "state": state, "prompt_ids": pre["ids"],
                             "n_text": pre["n_text"], "action_position": pre["action_pos"],
                             "valid": [bool(x) for x in pre["pad"]], "cases": cases})
        print(instr, "n_text", pre["n_text"], "gamma", picked[0].gamma, "entropy", [round(u, 4) for u in none["pre"]["entropy"]],
              "injected", picked[1]["pre"]["injected"])
    save_file(tensors, os.path.join(OUT, "expected.safetensors"))
    json.dump({"horizon": H, "action_dim": A, "observations": observations}, open(os.path.join(OUT, "expected.json"), "w"))
    total = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(OUT) for f in fs)
    print("fixture bytes", total)
    assert total < 2_000_000, total


if __name__ == "__main__":
    main()
