#!/usr/bin/env python3
"""Generate the LLaVA-VLA parity fixtures under tests/fixtures/llava-vla/.

    python3 tools/reference/llava_vla_fixtures.py

Writes
- tiny/: a tiny random LLaVA-VLA checkpoint in the official HF layout (config.json with
  `model_type` llava_qwen and the `mm_vision_tower_config` size extension, model.safetensors in
  bf16 with `model.*` keys, the last SigLIP layer absent, tied embeddings), a Qwen2-style
  byte-level BPE tokenizer.json trained here with `tokenizers`, and CALVIN `statistics.yaml`;
- obs{0,1}_{static,gripper}.png (200x200, 84x84), obs0_canvas.png (PIL composite) and
  obs0_pixels.png (the 384x384 bicubic image the processor normalizes) for the resampler checks;
- expected.json: ids, tokens, actions and per-step entropies / injections for every case;
- expected.safetensors: obs0's 730 visual tokens (debugging aid).

Everything comes from llava_vla_ref.LlavaVlaRef on the files written (checkpoint first, then
reloaded). Deterministic: fixed seeds, one thread.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from llava_vla_ref import SYS, LlavaVlaRef, composite  # noqa: E402
from uaor_ref import UaorConfig  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../tests/fixtures/llava-vla")
QWEN_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"
              r"|\s*[\r\n]+|\s+(?!\S)|\s+")
EMBED_STD = 0.25  # tied head: keeps the logit spread (and Action Entropy) mid-range
SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
INSTRUCTIONS = ["open the drawer", "push the pink block to the left"]
VISION = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=2, patch_size=14,
              image_size=384, layer_norm_eps=1e-6, hidden_act="gelu_pytorch_tanh", num_channels=3,
              vision_use_head=False)
LM = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2)


def tokenizer(path: str) -> int:
    """Qwen2's tokenizer structure (NFC, Qwen split regex, byte-level), a tiny trained vocabulary."""
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(QWEN_SPLIT), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    corpus = [SYS, "system\nuser\nassistant\n"] + INSTRUCTIONS + ["lift the red block", "turn on the lightbulb"]
    trainer = trainers.BpeTrainer(vocab_size=420, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False, special_tokens=[])
    tok.train_from_iterator(corpus * 4, trainer)
    base = tok.get_vocab_size(with_added_tokens=False)
    tok.add_special_tokens(SPECIALS)
    tok.save(path)
    json.dump({"model_max_length": 32768, "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>",
               "tokenizer_class": "Qwen2Tokenizer"}, open(os.path.join(os.path.dirname(path), "tokenizer_config.json"), "w"))
    return base


def fill(sd: dict, gen: torch.Generator, pos_scale: float = 0.5) -> dict:
    """Seeded values: 1/sqrt(fan_in) weights, norms near 1, small biases."""
    out = {}
    for k, v in sd.items():
        if k.endswith("bias"):
            t = torch.randn(v.shape, generator=gen) * 0.02
        elif "norm" in k:
            t = 1.0 + 0.1 * torch.randn(v.shape, generator=gen)
        elif "position_embedding" in k:
            t = torch.randn(v.shape, generator=gen) * pos_scale
        elif "embed_tokens" in k:
            t = torch.randn(v.shape, generator=gen) * EMBED_STD
        else:
            fan_in = int(np.prod(v.shape[1:]))
            t = torch.randn(v.shape, generator=gen) / fan_in**0.5
        out[k] = t.to(torch.bfloat16)
    return out


def checkpoint(d: str):
    from transformers import Qwen2Config, Qwen2ForCausalLM, SiglipVisionConfig, SiglipVisionModel

    os.makedirs(d, exist_ok=True)
    base = tokenizer(os.path.join(d, "tokenizer.json"))
    vocab = -(-(base + len(SPECIALS)) // 64) * 64
    gen = torch.Generator().manual_seed(8)
    tower = SiglipVisionModel(SiglipVisionConfig(**VISION))
    last = VISION["num_hidden_layers"] - 1
    vs = {f"model.vision_tower.vision_tower.vision_model.{k}": v for k, v in tower.state_dict().items() if f"layers.{last}." not in k}
    qc = Qwen2Config(vocab_size=vocab, rms_norm_eps=1e-6, rope_theta=1e6, tie_word_embeddings=True, **LM)
    lm = {k: v for k, v in Qwen2ForCausalLM(qc).state_dict().items() if k != "lm_head.weight"}
    d_lm, d_v = LM["hidden_size"], VISION["hidden_size"]
    proj = {"model.mm_projector.0.weight": torch.zeros(d_lm, d_v), "model.mm_projector.0.bias": torch.zeros(d_lm),
            "model.mm_projector.2.weight": torch.zeros(d_lm, d_lm), "model.mm_projector.2.bias": torch.zeros(d_lm),
            "model.image_newline": torch.zeros(d_lm)}
    sd = fill({**lm, **vs, **proj}, gen)
    sd["model.image_newline"] = torch.randn(d_lm, generator=gen).to(torch.bfloat16)
    save_file(sd, os.path.join(d, "model.safetensors"), metadata={"format": "pt"})
    cfg = {"architectures": ["LlavaQwenForCausalLM"], "model_type": "llava_qwen", "vocab_size": vocab,
           "hidden_act": "silu", "max_position_embeddings": 32768, "rms_norm_eps": 1e-6, "rope_theta": 1e6,
           "tie_word_embeddings": True, "use_sliding_window": False, "torch_dtype": "bfloat16",
           "bos_token_id": base, "eos_token_id": base + 2, **LM,
           "image_aspect_ratio": "square", "mm_patch_merge_type": "spatial_unpad", "mm_projector_type": "mlp2x_gelu",
           "mm_vision_select_layer": -2, "mm_vision_select_feature": "patch", "mm_hidden_size": d_v,
           "mm_vision_tower": "google/siglip-so400m-patch14-384", "mm_vision_tower_config": VISION,
           "mm_use_im_start_end": False, "mm_use_im_patch_token": False}
    json.dump(cfg, open(os.path.join(d, "config.json"), "w"), indent=2)
    rng = np.random.default_rng(3)
    mean = rng.normal(0, 0.5, 15).round(6)
    std = np.abs(rng.normal(0.3, 0.1, 15)).round(6) + 0.05
    fmt = lambda a: "[" + ", ".join(f"{x:.6f}" for x in a) + "]"  # noqa: E731
    with open(os.path.join(d, "statistics.yaml"), "w") as f:
        f.write("robot_obs:\n  - _target_: calvin_agent.utils.transforms.NormalizeVector\n"
                f"    mean: {fmt(mean)}\n    std: {fmt(std)}\n"
                "rgb_static:\n  - _target_: torchvision.transforms.Resize\n    size: 200\n"
                f"act_min_bound: {fmt(-np.ones(7))}\nact_max_bound: {fmt(np.ones(7))}\n")
    return mean, std


def image(rng, w, h):
    """A smooth colour field with some texture (resamplers differ visibly on it)."""
    y, x = np.mgrid[0:h, 0:w] / max(w, h)
    chans = [np.sin(6 * x * rng.uniform(0.5, 2) + rng.uniform(0, 6)) * np.cos(5 * y * rng.uniform(0.5, 2)) for _ in range(3)]
    arr = (np.stack(chans, -1) * 0.45 + 0.5) * 255 + rng.normal(0, 12, (h, w, 3))
    return Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8))


def case_json(name, cfg, out):
    steps = [{"entropy": s.entropy, "injected": s.injected} for s in out["steps"]] if cfg else None
    return {"name": name, "uaor": cfg.to_json() if cfg else None, "tokens": out["tokens"],
            "actions": out["actions"], "steps": steps}


def margin(out, gamma):
    return min(abs(u - gamma) for s in out["steps"] for u in s.entropy[:-1])


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tiny = os.path.join(ROOT, "tiny")
    mean, std = checkpoint(tiny)
    ref = LlavaVlaRef(tiny)
    rng = np.random.default_rng(11)
    observations = []
    for i, instr in enumerate(INSTRUCTIONS):
        static, grip = image(rng, 200, 200), image(rng, 84, 84)
        static.save(os.path.join(ROOT, f"obs{i}_static.png"))
        grip.save(os.path.join(ROOT, f"obs{i}_gripper.png"))
        robot_obs = (mean + std * rng.normal(0, 2, 15)).round(5).tolist()
        robot_obs[0] = float(mean[0] + 5 * std[0])  # beyond 3 sigma: the bin clip must hold
        args = (static, grip, robot_obs, instr)
        off = ref.predict(*args)
        if i == 0:
            canvas = composite(static, grip)
            canvas.save(os.path.join(ROOT, "obs0_canvas.png"))
            canvas.resize((384, 384), Image.BICUBIC).save(os.path.join(ROOT, "obs0_pixels.png"))
            save_file({"visual": off["visual"].contiguous()}, os.path.join(ROOT, "expected.safetensors"))
        none = ref.predict(*args, uaor=UaorConfig(trigger="none", alpha=0.06))
        assert none["tokens"] == off["tokens"]
        cases = [case_json("off", None, off), case_json("none", UaorConfig(trigger="none", alpha=0.06), none)]
        ents = sorted(u for s in none["steps"] for u in s.entropy[:-1])
        picked = None
        for q in (0.5, 0.45, 0.55, 0.4, 0.6, 0.35, 0.65, 0.3, 0.7, 0.25, 0.75):
            gamma = round(float(np.quantile(ents, q)), 3) + 0.0005
            cfg = UaorConfig(gamma=gamma, alpha=0.06)
            out = ref.predict(*args, uaor=cfg)
            if margin(out, gamma) > 1e-3:
                picked = (cfg, out)
                break
        assert picked, "no gamma with a safe margin"
        cases.append(case_json("entropy_partial", *picked))
        paper = UaorConfig(gamma=0.85, alpha=0.06)
        out = ref.predict(*args, uaor=paper)
        if margin(out, 0.85) > 1e-3:
            cases.append(case_json("entropy_g085_a006", paper, out))
        cfg = UaorConfig(trigger="all", alpha=0.06)
        cases.append(case_json("all_a006", cfg, ref.predict(*args, uaor=cfg)))
        cfg = UaorConfig(gamma=1.0, alpha=0.06)
        never = ref.predict(*args, uaor=cfg)
        assert never["tokens"] == off["tokens"]
        cases.append(case_json("never_fires", cfg, never))
        cfg = UaorConfig(gamma=picked[0].gamma, alpha=0.06)
        nonl = ref.predict(*args, uaor=cfg, include_newline=False)
        cases.append({**case_json("entropy_partial_no_newline", cfg, nonl), "include_newline": False})
        observations.append({"static": f"obs{i}_static.png", "gripper": f"obs{i}_gripper.png", "robot_obs": robot_obs,
                             "instruction": instr, "prompt_ids": off["prompt_ids"], "proprio_ids": off["proprio_ids"],
                             "seq_len": off["seq_len"], "cases": cases})
        print(instr, off["tokens"], [c["name"] for c in cases], "gamma", picked[0].gamma)
    json.dump({"vocab": ref.vocab, "observations": observations}, open(os.path.join(ROOT, "expected.json"), "w"), indent=1)


if __name__ == "__main__":
    main()
