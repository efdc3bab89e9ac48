#!/usr/bin/env python3
"""Generate the OpenVLA-OFT parity fixtures under tests/fixtures/openvla-oft/.

    python3 tools/reference/openvla_oft_fixtures.py           # rewrite tests/fixtures/openvla-oft/
    python3 tools/reference/openvla_oft_fixtures.py --check   # regenerate into a temp dir and compare

Writes
- tiny/: a tiny random OpenVLA-OFT checkpoint in exactly the official layout (config.json, two safetensors
  shards + model.safetensors.index.json, action_head--150000_checkpoint.pt, proprio_projector--150000_checkpoint.pt,
  dataset_statistics.json, tokenizer.json + tokenizer_config.json + special_tokens_map.json), f32;
- obs{0,1}_{primary,wrist}.png: the already-preprocessed 224x224 input images (lossless);
- expected.json: inputs, token ids, geometry, and for every case the expected actions / entropies / injections;
- expected.safetensors: intermediate tensors of obs0 (UaOR off) for stage-by-stage debugging.

Everything is computed by openvla_oft_ref.OpenVLAOFTRef from the files on disk (the checkpoint is written
first, then reloaded). Deterministic: fixed seeds, one CPU thread. See README.md in this folder.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
from collections import OrderedDict

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from openvla_oft_ref import (  # noqa: E402
    NUM_ACTION_TOKENS,
    PLACEHOLDER_ID,
    PROMPT_TEMPLATE,
    DDPWrapper,
    FusedProjector,
    L1RegressionActionHead,
    OpenVLAOFTRef,
    ProprioProjector,
    additive_mask,
    block_ids_for,
)
from uaor_ref import UaorConfig  # noqa: E402
from vision_fixtures import build as build_timm, randomize as randomize_vit  # noqa: E402

import transformers  # noqa: E402
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402

transformers.logging.set_verbosity_error()

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
OUT_DIR = os.path.join(REPO, "tests", "fixtures", "openvla-oft")
STEP = 150000
UNNORM_KEY = "libero_spatial_no_noops"
MAX_BYTES = 3_000_000
MARGIN = 2e-3

# ---- sizes ------------------------------------------------------------------------------------------------------
IDS = ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"]
TIMM_ARGS = [
    dict(img_size=224, patch_size=14, embed_dim=32, depth=3, num_heads=2, mlp_ratio=4.0, init_values=1e-5,
         reg_tokens=4, class_token=True, no_embed_class=True, global_pool="token", qkv_bias=True),
    dict(img_size=224, patch_size=14, embed_dim=48, depth=3, num_heads=2, mlp_ratio=3.7362, init_values=None,
         reg_tokens=0, class_token=False, no_embed_class=False, global_pool="map", qkv_bias=True),
]
D = 64  # LLM width
LLM = dict(hidden_size=D, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=4,
           rms_norm_eps=1e-6, rope_theta=10000.0, max_position_embeddings=2048)
N_TRAINED_TOKENS = 190  # BPE pieces besides <unk> <s> </s>, the 256 byte tokens and <PAD>

# ---- inputs -----------------------------------------------------------------------------------------------------
# Two LIBERO-Spatial instructions; obs0 starts upper-case (the prompt lower-cases it).
OBS = [
    dict(instruction="Pick up the black bowl between the plate and the ramekin and place it on the plate",
         proprio=[-0.052, 0.241, 1.187, 3.121, -0.094, -0.083, 0.0412, -0.0389]),
    dict(instruction="pick up the black bowl next to the cookie box and place it on the plate",
         proprio=[-0.452, -0.27, 0.902, 2.512, 0.651, 0.204, 0.0032, -0.0049]),
]

# ---- UaOR cases -------------------------------------------------------------------------------------------------
GAMMA_PARTIAL = 0.65  # chosen so that only some layers trigger (checked below)
CASES = [
    ("off", None),
    ("entropy_g050_a005", UaorConfig(gamma=0.5, alpha=0.05, trigger="entropy")),
    ("entropy_g065_a030", UaorConfig(gamma=GAMMA_PARTIAL, alpha=0.3, trigger="entropy")),
    ("all_a005", UaorConfig(gamma=0.8, alpha=0.05, trigger="all")),
    ("none", UaorConfig(gamma=0.8, alpha=0.3, trigger="none")),
]

# ---- weight knobs (so the outputs are not degenerate; see README) -----------------------------------------------
KNOBS = dict(
    seed=20250,
    embed_std=1.0,
    lm_head_scale=2.0,
    writer_scale=[1.0, 1.5, 2.5, 3.0],  # o_proj and down_proj of each LLM layer
    qk_scale=1.5,
    lens_align=[4.0, 0.0, 0.0, 0.0],  # per layer: o_proj output partly along a few lm_head rows (sharper lens)
    align_tokens=4,
    norm_spread=0.2,
    proj_gain=1.0,
    head_out_scale=0.5,
)


# ================================================================================================================
# tokenizer


LIBERO_CORPUS = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl from table center and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
    "pick up the black bowl on the ramekin and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
    "pick up the black bowl on the stove and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl on the wooden cabinet and place it on the plate",
    "open the top drawer and put the bowl inside",
    "put the cream cheese in the bowl",
    "turn on the stove and put the moka pot on it",
    "put both the alphabet soup and the tomato sauce in the basket",
    "pick up the ketchup and place it in the basket",
    "close the microwave",
    "push the plate to the front of the stove",
]


def build_tokenizer(out: str) -> dict:
    """A small Llama-2-style tokenizer.json: BPE with byte_fallback, normalizer Prepend("▁") + Replace(" ", "▁"),
    no pre-tokenizer, <unk>/<s>/</s> = 0/1/2, <0x00>..<0xFF> = 3..258, then the learned pieces, then <PAD>
    (added token, like OpenVLA's 32000). Post-processor adds <s>."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

    # Train the pieces with words split on "▁" and punctuation isolated (SentencePiece-like: merges never
    # cross a word start or touch punctuation). "\n" is not in the training text, so it falls back to <0x0A>.
    t = Tokenizer(models.BPE(unk_token="<unk>"))
    t.normalizer = normalizers.Sequence([normalizers.Prepend("\u2581"), normalizers.Replace(" ", "\u2581")])
    t.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="never", split=True),
         pre_tokenizers.Punctuation(behavior="isolated")])
    corpus = [PROMPT_TEMPLATE.replace("\n", " ").format(s) for s in LIBERO_CORPUS] + LIBERO_CORPUS
    corpus.append("0 1 2 3 4 5 6 7 8 9 , . ' - ! ; ( ) / a b c d e f g h i j k l m n o p q r s t u v w x y z")
    trainer = trainers.BpeTrainer(vocab_size=N_TRAINED_TOKENS, show_progress=False,
                                  initial_alphabet=list("abcdefghijklmnopqrstuvwxyz0123456789\u2581"))
    t.train_from_iterator(corpus, trainer)
    trained = json.loads(t.to_str())["model"]
    pieces = sorted(trained["vocab"], key=trained["vocab"].get)
    assert len(pieces) == N_TRAINED_TOKENS, len(pieces)

    vocab = OrderedDict([("<unk>", 0), ("<s>", 1), ("</s>", 2)])
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)
    for p in pieces:
        assert p not in vocab, p
        vocab[p] = len(vocab)
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in trained["merges"]]

    tok = Tokenizer(models.BPE(vocab=dict(vocab), merges=merges, unk_token="<unk>", fuse_unk=True, byte_fallback=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("\u2581"), normalizers.Replace(" ", "\u2581")])
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence([decoders.Replace("\u2581", " "), decoders.ByteFallback(), decoders.Fuse(),
                                     decoders.Strip(content=" ", left=1, right=0)])
    from tokenizers import AddedToken

    tok.add_special_tokens([AddedToken(s, normalized=False, special=True) for s in ("<unk>", "<s>", "</s>")])
    tok.add_special_tokens([AddedToken("<PAD>", normalized=False, special=True)])
    tok.post_processor = processors.TemplateProcessing(
        single="<s> $A", pair="<s> $A <s> $B", special_tokens=[("<s>", 1)])
    assert tok.token_to_id("<PAD>") == len(vocab)
    tok.save(os.path.join(out, "tokenizer.json"))

    def at(content):
        return {"content": content, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False}

    pad_id = tok.token_to_id("<PAD>")
    tcfg = {
        "add_bos_token": True,
        "add_eos_token": False,
        "added_tokens_decoder": {str(i): {**at(s), "special": True} for s, i in
                                 [("<unk>", 0), ("<s>", 1), ("</s>", 2), ("<PAD>", pad_id)]},
        "bos_token": "<s>",
        "clean_up_tokenization_spaces": False,
        "eos_token": "</s>",
        "legacy": True,
        "model_max_length": 2048,
        "pad_token": "<PAD>",
        "padding_side": "right",
        "sp_model_kwargs": {},
        "tokenizer_class": "LlamaTokenizer",
        "unk_token": "<unk>",
        "use_default_system_prompt": False,
    }
    with open(os.path.join(out, "tokenizer_config.json"), "w") as f:
        json.dump(tcfg, f, indent=2)
        f.write("\n")
    with open(os.path.join(out, "special_tokens_map.json"), "w") as f:
        json.dump({"bos_token": at("<s>"), "eos_token": at("</s>"), "pad_token": at("<PAD>"),
                   "unk_token": at("<unk>")}, f, indent=2)
        f.write("\n")
    return {"size": tok.get_vocab_size(with_added_tokens=True), "pad_id": pad_id,
            "space_id": tok.token_to_id("\u2581")}


# ================================================================================================================
# dataset statistics (LIBERO-like magnitudes)


def dataset_statistics() -> dict:
    r6 = lambda xs: [round(float(x), 6) for x in xs]  # noqa: E731
    a_q01 = [-0.7454, -0.6664, -0.9375, -0.1125, -0.1693, -0.1997, -1.0]
    a_q99 = [0.9375, 0.8625, 0.9375, 0.1350, 0.1768, 0.2068, 1.0]
    action = {
        "mean": r6([0.1534, 0.1369, -0.1551, -0.0051, -0.0112, -0.0204, -0.0417]),
        "std": r6([0.4127, 0.3491, 0.5082, 0.0378, 0.0707, 0.0574, 0.9991]),
        "max": r6([0.9375, 0.9375, 0.9375, 0.1971, 0.3375, 0.3750, 1.0]),
        "min": r6([-0.9375, -0.9375, -0.9375, -0.1875, -0.3675, -0.3600, -1.0]),
        "q01": r6(a_q01),
        "q99": r6(a_q99),
        "mask": [True] * 6 + [False],
    }
    proprio = {
        "mean": r6([-0.0247, 0.1066, 1.0581, 3.0071, -0.1384, -0.0765, 0.0267, -0.0270]),
        "std": r6([0.1050, 0.1519, 0.1044, 0.0851, 0.2357, 0.1231, 0.0147, 0.0145]),
        "max": r6([0.1724, 0.3925, 1.3185, 3.4131, 0.6527, 0.3452, 0.0402, -0.0009]),
        "min": r6([-0.4814, -0.3023, 0.8888, 2.4706, -1.0631, -0.4769, 0.0010, -0.0401]),
        "q01": r6([-0.4201, -0.2811, 0.9078, 2.7224, -0.7623, -0.3929, 0.0019, -0.0400]),
        "q99": r6([0.1381, 0.3710, 1.2812, 3.2069, 0.4104, 0.2456, 0.0399, -0.0015]),
    }
    return {UNNORM_KEY: {"action": action, "proprio": proprio, "num_transitions": 52970, "num_trajectories": 432}}


# ================================================================================================================
# images


def make_image(rng: np.random.Generator, H: int = 224) -> np.ndarray:
    """A random but PNG-compressible scene: gradient background, rectangles, discs, a coarse texture."""
    yy, xx = np.mgrid[0:H, 0:H].astype(np.float64) / (H - 1)
    c0, c1, c2 = rng.uniform(0, 255, (3, 3))
    img = 0.6 * (c0 * (1 - xx[..., None]) + c1 * (xx * (1 - yy))[..., None] + c2 * (xx * yy)[..., None])
    for _ in range(int(rng.integers(6, 12))):
        y0, x0 = rng.integers(0, H - 20, 2)
        h, w = rng.integers(10, 90, 2)
        img[y0:y0 + h, x0:x0 + w] = rng.uniform(0, 255, 3)
    for _ in range(4):
        cy, cx = rng.uniform(0, H, 2)
        r = rng.uniform(8, 40)
        img[(yy * (H - 1) - cy) ** 2 + (xx * (H - 1) - cx) ** 2 < r * r] = rng.uniform(0, 255, 3)
    tex = rng.integers(-6, 7, (H // 4, H // 4, 3)).repeat(4, 0).repeat(4, 1)
    return np.clip(np.round(img + tex), 0, 255).astype(np.uint8)


# ================================================================================================================
# checkpoint


def config_json(vocab_size: int, pad_id: int, stats: dict) -> dict:
    text_config = {
        "model_type": "llama",
        "architectures": ["LlamaForCausalLM"],
        "vocab_size": vocab_size,
        "hidden_size": LLM["hidden_size"],
        "intermediate_size": LLM["intermediate_size"],
        "num_hidden_layers": LLM["num_hidden_layers"],
        "num_attention_heads": LLM["num_attention_heads"],
        "num_key_value_heads": LLM["num_key_value_heads"],
        "head_dim": LLM["hidden_size"] // LLM["num_attention_heads"],
        "hidden_act": "silu",
        "max_position_embeddings": LLM["max_position_embeddings"],
        "initializer_range": 0.02,
        "rms_norm_eps": LLM["rms_norm_eps"],
        "rope_theta": LLM["rope_theta"],
        "rope_scaling": None,
        "attention_bias": False,
        "attention_dropout": 0.0,
        "mlp_bias": False,
        "pretraining_tp": 1,
        "tie_word_embeddings": False,
        "use_cache": True,
        "bos_token_id": 1,
        "eos_token_id": 2,
        "pad_token_id": pad_id,
        "torch_dtype": "float32",
    }
    return {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {
            "AutoConfig": "configuration_prismatic.OpenVLAConfig",
            "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction",
        },
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [224, 224],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": stats,
        "output_projector_states": False,
        "pad_to_multiple_of": 64,
        "pad_token_id": pad_id,
        "text_config": text_config,
        "timm_model_ids": IDS,
        "timm_model_args": TIMM_ARGS,
        "timm_override_act_layers": [None, None],
        "torch_dtype": "float32",
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


@torch.no_grad()
def build_weights(vocab_size: int, knobs: dict):
    """Seeded random weights for every tensor, keys exactly as the official checkpoint."""
    torch.manual_seed(knobs["seed"])
    gen = torch.Generator().manual_seed(knobs["seed"])

    def rn(*shape):
        return torch.randn(*shape, generator=gen)

    def linear_(lin, gain=1.0, bias_std=0.1):
        lin.weight.copy_(gain * rn(*lin.weight.shape) / math.sqrt(lin.weight.shape[1]))
        if lin.bias is not None:
            lin.bias.copy_(bias_std * rn(*lin.bias.shape))

    def ln_(ln, spread=0.2):
        ln.weight.copy_(1.0 + spread * rn(*ln.weight.shape))
        if getattr(ln, "bias", None) is not None:
            ln.bias.copy_(0.1 * rn(*ln.bias.shape))

    sd = OrderedDict()
    # vision backbone: timm modules, randomized by vision_fixtures.randomize (LayerScale O(1), norms ~1)
    vits = []
    for mid, args, prefix in zip(IDS, TIMM_ARGS, ["vision_backbone.featurizer.", "vision_backbone.fused_featurizer."]):
        vit = build_timm(mid, args).eval()
        randomize_vit(vit, gen)
        for k, v in vit.state_dict().items():
            sd[prefix + k.replace(".gamma", ".scale_factor")] = v.contiguous().clone()
        vits.append(vit)
    vision_dim = sum(v.embed_dim for v in vits)

    proj = FusedProjector(vision_dim, D)
    for lin in (proj.fc1, proj.fc2, proj.fc3):
        linear_(lin, gain=knobs["proj_gain"])
    for k, v in proj.state_dict().items():
        sd["projector." + k] = v.contiguous().clone()

    cfg = LlamaConfig(vocab_size=vocab_size, tie_word_embeddings=False, **LLM)
    llm = LlamaForCausalLM(cfg).float()
    m = llm.model
    m.embed_tokens.weight.copy_(knobs["embed_std"] * rn(vocab_size, D))
    for i, layer in enumerate(m.layers):
        a, f = layer.self_attn, layer.mlp
        for lin in (a.q_proj, a.k_proj):
            linear_(lin, gain=knobs["qk_scale"])
        linear_(a.v_proj)
        linear_(a.o_proj, gain=knobs["writer_scale"][i])
        linear_(f.gate_proj)
        linear_(f.up_proj)
        linear_(f.down_proj, gain=knobs["writer_scale"][i])
        layer.input_layernorm.weight.copy_(1.0 + knobs["norm_spread"] * rn(D))
        layer.post_attention_layernorm.weight.copy_(1.0 + knobs["norm_spread"] * rn(D))
    m.norm.weight.copy_(1.0 + knobs["norm_spread"] * rn(D))
    llm.lm_head.weight.copy_(knobs["lm_head_scale"] * rn(vocab_size, D) / math.sqrt(D))
    # Entropy profile: layer i's o_proj also writes along a few lm_head rows (weight lens_align[i]), so the
    # logit lens of the early residual stream is sharp (low entropy) and it blurs as later layers add to it.
    for i, layer in enumerate(m.layers):
        beta = knobs["lens_align"][i]
        if beta:
            rows = torch.randperm(vocab_size, generator=gen)[: knobs["align_tokens"]]
            h = llm.lm_head.weight[rows]
            h = h / h.norm(dim=1, keepdim=True)  # [k, d] output directions
            u = rn(len(rows), D)
            u = u / u.norm(dim=1, keepdim=True)  # [k, d] input directions
            layer.self_attn.o_proj.weight.add_(beta * h.t() @ u)
    for k, v in llm.state_dict().items():
        sd["language_model." + k] = v.contiguous().clone()

    head = L1RegressionActionHead(D, D)
    hm = head.model
    ln_(hm.layer_norm1)
    linear_(hm.fc1)
    for b in hm.mlp_resnet_blocks:
        ln_(b.ffn[0])
        linear_(b.ffn[1])
    ln_(hm.layer_norm2)
    linear_(hm.fc2, gain=knobs["head_out_scale"])
    prop = ProprioProjector(D, 8)
    linear_(prop.fc1, gain=2.0)
    linear_(prop.fc2)
    return sd, DDPWrapper(head).state_dict(), DDPWrapper(prop).state_dict()


def save_shards(sd: "OrderedDict[str, torch.Tensor]", out: str, n_shards: int = 2):
    """HF sharding: tensors in state-dict order, a new shard when the next tensor would pass max_shard_size."""
    total = sum(v.numel() * v.element_size() for v in sd.values())
    max_shard = total // n_shards + 1
    shards, cur, cur_size = [], OrderedDict(), 0
    for k, v in sd.items():
        sz = v.numel() * v.element_size()
        if cur and cur_size + sz > max_shard and len(shards) < n_shards - 1:
            shards.append(cur)
            cur, cur_size = OrderedDict(), 0
        cur[k] = v
        cur_size += sz
    shards.append(cur)
    assert len(shards) == n_shards
    weight_map = {}
    for i, s in enumerate(shards):
        name = f"model-{i + 1:05d}-of-{n_shards:05d}.safetensors"
        save_file(s, os.path.join(out, name), metadata={"format": "pt"})
        for k in s:
            weight_map[k] = name
    with open(os.path.join(out, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}, f, indent=2)
        f.write("\n")
    return [list(s)[0] for s in shards]


def write_checkpoint(ck: str, knobs: dict) -> dict:
    os.makedirs(ck, exist_ok=True)
    tk = build_tokenizer(ck)
    vocab_size = ((tk["size"] + 63) // 64) * 64  # resize_token_embeddings(len(tokenizer), pad_to_multiple_of=64)
    stats = dataset_statistics()
    with open(os.path.join(ck, "dataset_statistics.json"), "w") as f:
        json.dump(stats, f, indent=2)
        f.write("\n")
    with open(os.path.join(ck, "config.json"), "w") as f:
        json.dump(config_json(vocab_size, tk["pad_id"], stats), f, indent=2)
        f.write("\n")
    sd, head_sd, prop_sd = build_weights(vocab_size, knobs)
    shard_starts = save_shards(sd, ck)
    torch.save(head_sd, os.path.join(ck, f"action_head--{STEP}_checkpoint.pt"))
    torch.save(prop_sd, os.path.join(ck, f"proprio_projector--{STEP}_checkpoint.pt"))
    return {**tk, "vocab_size": vocab_size, "shard_first_keys": shard_starts}


# ================================================================================================================
# running the reference


def load_obs(d: str, i: int):
    return [np.asarray(Image.open(os.path.join(d, f"obs{i}_{v}.png")).convert("RGB")) for v in ("primary", "wrist")]


@torch.no_grad()
def run_all(ref: OpenVLAOFTRef, out: str):
    res = {}
    for i, ob in enumerate(OBS):
        imgs = load_obs(out, i)
        for name, ucfg in CASES:
            res[(i, name)] = ref.predict(imgs, ob["proprio"], ob["instruction"], uaor=ucfg)
    return res


@torch.no_grad()
def upstream_style(ref: OpenVLAOFTRef, out: str, i: int) -> np.ndarray:
    """Cross-check of the layout and read-out, written the way upstream's predict_action composes it: zero the
    56 action-token embeddings, splice the projected patches (+ proprio) after BOS, run HF's own Llama forward
    with an all-zero 4-D mask, slice hidden_states[-1] at [NUM_PATCHES + NUM_PROMPT_TOKENS, +56)."""
    ob = OBS[i]
    inp = ref.build_inputs(load_obs(out, i), ob["proprio"], ob["instruction"])
    ids = torch.tensor([inp["sequence_ids"]])
    emb = ref.llm.model.embed_tokens(ids)
    action_mask = torch.zeros(ids.shape, dtype=torch.bool)
    action_mask[0, -1 - NUM_ACTION_TOKENS:-1] = True
    emb = emb * ~action_mask[..., None]
    mm = torch.cat([emb[:, :1], inp["obs_tokens"][None], emb[:, 1:]], dim=1)
    L = mm.shape[1]
    zero4d = torch.zeros(1, 1, L, L)
    o = ref.llm(inputs_embeds=mm, attention_mask=zero4d, output_hidden_states=True, use_cache=False)
    num_patches = inp["num_obs_tokens"]
    num_prompt_tokens = len(inp["prompt_ids"]) - 1
    rows = o.hidden_states[-1][:, num_patches + num_prompt_tokens: num_patches + num_prompt_tokens + NUM_ACTION_TOKENS]
    return ref.action_head.predict_action(rows)[0].numpy()


STATS = {}  # filled by check(), printed in the summary


def check(ref, res, out) -> list[str]:
    problems = []
    gammas = sorted({c.gamma for _, c in CASES if c is not None})
    for i in range(len(OBS)):
        off = res[(i, "off")]
        # HF parity of the reference path + the upstream-style composition
        up = upstream_style(ref, out, i)
        err = float(np.abs(up - off["normalized_actions"]).max())
        STATS[f"obs{i}_upstream_style_max_abs_err"] = err
        if err > 1e-5:
            problems.append(f"obs{i}: upstream-style actions differ by {err:.2e}")
        # bidirectional matters: the causal forward gives different actions
        causal = ref.predict(load_obs(out, i), OBS[i]["proprio"], OBS[i]["instruction"], causal=True)
        if float(np.abs(causal["normalized_actions"] - off["normalized_actions"]).max()) < 1e-2:
            problems.append(f"obs{i}: causal == bidirectional")
        # bidirectional: perturbing the </s> input embedding changes the final hidden state at 512+P
        inp = ref.build_inputs(load_obs(out, i), OBS[i]["proprio"], OBS[i]["instruction"])
        x = inp["inputs_embeds"].clone()
        x[0, inp["stop_position"]] += 1.0
        L = x.shape[1]
        pert = ref.dec.forward(x, additive_mask(block_ids_for("bidirectional", 1, L), [L]), [L]).final
        h0 = inp["head_positions"][0]
        if float((pert[0, h0] - off["final"][h0]).abs().max()) < 1e-4:
            problems.append(f"obs{i}: </s> does not reach the first read-out row")
        # actions vary across the 8 steps and dims
        na = off["normalized_actions"]
        if na.std(axis=0).min() < 0.01:
            problems.append(f"obs{i}: actions barely vary across steps: {na.std(axis=0)}")
        if not torch.equal(res[(i, "none")]["final"], off["final"]) or not np.array_equal(
                res[(i, "none")]["actions"], off["actions"]):
            problems.append(f"obs{i}: none != off")
        for name, ucfg in CASES:
            r = res[(i, name)]
            if ucfg is None:
                continue
            for e in r["entropy"]:
                STATS["min_entropy_gamma_gap"] = min(STATS.get("min_entropy_gamma_gap", 1.0),
                                                     min(abs(e - g) for g in gammas))
                for g in gammas:
                    if abs(e - g) < MARGIN:
                        problems.append(f"obs{i} {name}: entropy {e:.4f} within {MARGIN} of gamma {g}")
            if ucfg.trigger != "none" and any(r["injected"]):
                d = float(np.abs(r["normalized_actions"] - off["normalized_actions"]).max())
                if d < 1e-4:
                    problems.append(f"obs{i} {name}: injection does not change the actions ({d:.1e})")
        inj = res[(i, "entropy_g065_a030")]["injected"][1:]
        if not (0 < sum(inj) < len(inj)):
            problems.append(f"obs{i}: gamma {GAMMA_PARTIAL} does not trigger partially: {inj}")
    d01 = float(np.abs(res[(0, "off")]["normalized_actions"] - res[(1, "off")]["normalized_actions"]).max())
    if d01 < 0.05:
        problems.append(f"actions do not vary across observations: {d01:.3f}")
    return problems


def dir_size(d: str) -> int:
    return sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(d) for f in fs)


def tolist(a):
    return None if a is None else np.asarray(a).tolist()


def generate(out: str, knobs: dict = KNOBS, strict: bool = True) -> dict:
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.makedirs(out)
    ck = os.path.join(out, "tiny")
    info = write_checkpoint(ck, knobs)
    rng = np.random.default_rng(knobs["seed"] + 7)
    for i in range(len(OBS)):
        for view in ("primary", "wrist"):
            Image.fromarray(make_image(rng)).save(os.path.join(out, f"obs{i}_{view}.png"), format="PNG", optimize=True)

    ref = OpenVLAOFTRef(ck)  # everything below comes from the files on disk
    assert ref.space_id == info["space_id"]
    res = run_all(ref, out)
    problems = check(ref, res, out)
    if problems and strict:
        raise SystemExit("fixture checks failed:\n  " + "\n  ".join(problems))

    # ---- expected.json
    obs_docs = []
    for i, ob in enumerate(OBS):
        off = res[(i, "off")]
        cases = []
        for name, ucfg in CASES:
            r = res[(i, name)]
            cases.append({
                "name": name,
                "uaor": None if ucfg is None else ucfg.to_json(),
                "actions": tolist(r["actions"]),
                "normalized_actions": [[float(x) for x in row] for row in r["normalized_actions"]],
                "entropy": r["entropy"],
                "injected": r["injected"],
            })
        obs_docs.append({
            "images": [f"obs{i}_primary.png", f"obs{i}_wrist.png"],
            "proprio": ob["proprio"],
            "proprio_normalized": tolist(off["proprio_normalized"]),
            "instruction": ob["instruction"],
            "prompt": PROMPT_TEMPLATE.format(ob["instruction"].lower()),
            "prompt_ids": off["prompt_ids"],
            "sequence_ids": off["sequence_ids"],
            "P": off["P"],
            "L": off["L"],
            "head_positions": off["head_positions"],
            "entropy_positions": off["entropy_positions"],
            "memory_rows": off["memory_rows"],
            "stop_position": off["stop_position"],
            "cases": cases,
        })
    doc = {
        "checkpoint": "tiny",
        "unnorm_key": UNNORM_KEY,
        "num_images": 2,
        "dtype": "float32",
        "tokens": {"bos": ref.bos_id, "eos": ref.eos_id, "space": ref.space_id, "pad": info["pad_id"],
                   "placeholder": PLACEHOLDER_ID, "tokenizer_size": info["size"], "vocab_size": info["vocab_size"]},
        "notes": ("positions are [start, end) in the LLM sequence; head_positions = [L-58, L-2) (spec §8), "
                  "entropy_positions = [L-57, L-1) (UaOR author's set), memory_rows = [1, 514); "
                  "injected[i] = layer i's FFN got the injection; entropy[i] = Action Entropy of layer i's output "
                  "(last layer included); actions are float64, un-normalized with the q01/q99 and mask of unnorm_key"),
        "observations": obs_docs,
    }
    with open(os.path.join(out, "expected.json"), "w") as f:
        f.write(dump_json(doc))

    # ---- expected.safetensors (obs0, UaOR off)
    off = res[(0, "off")]
    (dino0, sig0), _ = off["vision_per_image"]
    # (pixel values are not stored: 2.4 MB; recompute them from the PNGs)
    tensors = {
        "obs0.primary.dinov2_features": dino0[0],  # [256, 32] block depth-2 output, prefix tokens dropped
        "obs0.primary.siglip_features": sig0[0],  # [256, 48]
        "obs0.obs_tokens": off["obs_tokens"],  # [513, d] projected patches (primary, wrist) + proprio token
        "obs0.final_hidden": off["final"],  # [L, d] after the final RMSNorm
    }
    save_file({k: v.contiguous().float() for k, v in tensors.items()}, os.path.join(out, "expected.safetensors"))

    for dp, _, fs in os.walk(out):
        for f in fs:
            os.chmod(os.path.join(dp, f), 0o644)
    size = dir_size(out)
    if strict:
        assert size < MAX_BYTES, size
        assert dir_size(ck) < MAX_BYTES, dir_size(ck)

    summary = {
        "bytes_total": size,
        "bytes_checkpoint": dir_size(ck),
        "tokens": doc["tokens"],
        "shard_first_keys": info["shard_first_keys"],
        "problems": problems,
        **STATS,
    }
    for i in range(len(OBS)):
        od = obs_docs[i]
        summary[f"obs{i}"] = {
            "P": od["P"], "L": od["L"], "prompt_ids": od["prompt_ids"],
            "cases": {c["name"]: {"entropy": None if c["entropy"] is None else [round(e, 4) for e in c["entropy"]],
                                  "injected": c["injected"],
                                  "a0": [round(x, 4) for x in c["actions"][0]]} for c in od["cases"]},
        }
    return summary


def dump_json(doc: dict) -> str:
    """Readable but compact: nested objects on their own lines, arrays of numbers on one line."""
    def enc(v, ind):
        pad = "  " * ind
        if isinstance(v, dict):
            if not v:
                return "{}"
            items = [f"{pad}  {json.dumps(k)}: {enc(x, ind + 1)}" for k, x in v.items()]
            return "{\n" + ",\n".join(items) + "\n" + pad + "}"
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            return "[\n" + ",\n".join(pad + "  " + enc(x, ind + 1) for x in v) + "\n" + pad + "]"
        return json.dumps(v, separators=(",", ":"), ensure_ascii=False)
    return enc(doc, 0) + "\n"


def compare_dirs(a: str, b: str) -> list[str]:
    bad = []
    fa = sorted(os.path.relpath(os.path.join(dp, f), a) for dp, _, fs in os.walk(a) for f in fs)
    fb = sorted(os.path.relpath(os.path.join(dp, f), b) for dp, _, fs in os.walk(b) for f in fs)
    if fa != fb:
        bad.append(f"file lists differ: {sorted(set(fa) ^ set(fb))}")
    for rel in sorted(set(fa) & set(fb)):
        pa, pb = os.path.join(a, rel), os.path.join(b, rel)
        if open(pa, "rb").read() == open(pb, "rb").read():
            continue
        if rel.endswith(".pt"):
            x, y = torch.load(pa, weights_only=True), torch.load(pb, weights_only=True)
            if list(x) == list(y) and all(torch.equal(x[k], y[k]) for k in x):
                continue
        bad.append(f"{rel} differs")
    return bad


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=OUT_DIR)
    ap.add_argument("--check", action="store_true", help="regenerate into a temp dir and compare with --out")
    ap.add_argument("--explore", default=None, help="JSON knob overrides; print the summary, write to a temp dir")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    if args.explore is not None:
        knobs = {**KNOBS, **json.loads(args.explore)}
        tmp = tempfile.mkdtemp()
        print(json.dumps(generate(tmp, knobs, strict=False)))
        shutil.rmtree(tmp)
        return
    if args.check:
        tmp = tempfile.mkdtemp()
        generate(tmp)
        bad = compare_dirs(tmp, args.out)
        shutil.rmtree(tmp)
        print("check:", "OK" if not bad else "\n  ".join(["MISMATCH"] + bad))
        sys.exit(1 if bad else 0)
    print(json.dumps(generate(args.out)))


if __name__ == "__main__":
    main()
