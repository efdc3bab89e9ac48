#!/usr/bin/env python3
"""Generate the CogACT parity fixtures under tests/fixtures/cogact/.

    python3 tools/reference/cogact_fixtures.py                      # rewrite tests/fixtures/cogact/
    python3 tools/reference/cogact_fixtures.py --check              # regenerate into a temp dir and compare
    python3 tools/reference/cogact_fixtures.py --upstream DIR       # also cross-check the DiT and both samplers
                                                                    # against upstream's action_model/ (a checkout
                                                                    # of microsoft/CogACT; run, never copied)
    python3 tools/reference/cogact_fixtures.py --explore '{"dit_out_gain": 0.8}'   # try other weight knobs

Writes
- tiny/: a tiny random CogACT checkpoint in the official layout: config.json (`vla` + the project's size
  fields), dataset_statistics.json, checkpoints/CogACT-tiny.pt (torch.save({"model": {vision_backbone,
  projector, llm_backbone, action_model, ema_diffusion}})), plus tokenizer.json (the official repo has
  none: Llama-2's comes from meta-llama/Llama-2-7b-hf), f32;
- obs0.png (224x224) and obs1.png (320x256, resized by the pipeline), obs1_resized.png (PIL's bicubic
  224x224 result, for the Rust resize test);
- expected.json: inputs, token ids, geometry, and per case the raw DDIM sample, the actions, entropies,
  decisions; an adaptive-ensemble example;
- expected.safetensors: per observation the initial noise [16, 7], the cognition feature (UaOR off) and
  the projected patches; obs{i}_noise.npy: the same noise as float32 [16, 7] .npy files.

Everything expected comes from cogact_ref.CogACTRef reading the files on disk. Deterministic: fixed
seeds, one CPU thread.
"""

from __future__ import annotations

import argparse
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
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cogact_ref import (  # noqa: E402
    DINO_ID,
    SIGLIP_ID,
    DIT_DEFAULTS,
    DiT,
    CogACTRef,
    Projector,
    SeededNormal,
    UaorConfig,
    adaptive_ensemble,
    cosine_betas,
    ddim_timesteps,
    section_timesteps,
)
from openvla_oft_fixtures import (  # noqa: E402
    LLM,
    TIMM_ARGS,
    build_tokenizer,
    compare_dirs,
    dir_size,
    dump_json,
    make_image,
)
from vision_fixtures import build as build_timm, randomize as randomize_vit  # noqa: E402

import transformers  # noqa: E402
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402

transformers.logging.set_verbosity_error()

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
OUT_DIR = os.path.join(REPO, "tests", "fixtures", "cogact")
UNNORM_KEY = "fractal20220817_data"
MAX_BYTES = 3_000_000
MARGIN = 2e-3
D = LLM["hidden_size"]
ACTION_MODEL_TYPE = "DiT-tiny"  # outside the official table: sizes come from action_model_args
DIT_ARGS = dict(DIT_DEFAULTS, depth=2, hidden_size=32, num_heads=2, token_size=D)

OBS = [
    dict(instruction="Pick coke can", size=(224, 224)),
    dict(instruction="move blue plastic bottle near pepsi can", size=(320, 256)),
]
SEED_CASE = 7  # the "seed" case draws its noise with SeededNormal(7), like the Rust side

GAMMA_PARTIAL = 0.6
# name, uaor, sampler, steps, cfg scale, noise ("fixed" = the stored noise, "seed" = SeededNormal(SEED_CASE))
CASES = [
    ("off", None, "ddim", 10, 1.5, "fixed"),
    ("entropy_g060_a005", UaorConfig(gamma=GAMMA_PARTIAL, alpha=0.05), "ddim", 10, 1.5, "fixed"),
    ("entropy_g080_a030", UaorConfig(gamma=0.8, alpha=0.3), "ddim", 10, 1.5, "fixed"),
    ("all_a030", UaorConfig(gamma=0.8, alpha=0.3, trigger="all"), "ddim", 10, 1.5, "fixed"),
    ("none", UaorConfig(gamma=0.8, alpha=0.3, trigger="none"), "ddim", 10, 1.5, "fixed"),
    ("no_cfg", None, "ddim", 10, 1.0, "fixed"),
    ("ddim5_cfg3", None, "ddim", 5, 3.0, "fixed"),
    ("ddpm100", None, "ddpm", 100, 1.5, "seed"),
    ("seed", None, "ddim", 10, 1.5, "seed"),
]

KNOBS = dict(
    seed=4242,
    embed_std=1.0,
    lm_head_scale=2.0,
    writer_scale=[1.0, 1.5, 2.5, 3.0],
    qk_scale=1.5,
    lens_align=[4.0, 0.0, 0.0, 0.0],
    align_tokens=4,
    norm_spread=0.2,
    proj_gain=1.0,
    dit_x_gain=0.3,
    dit_pos_std=5.0,
    dit_block_gain=0.25,
    dit_cond_gain=1.0,
    dit_out_gain=1.0,
    dit_out_noise=0.1,
)


# ================================================================================================================
# checkpoint


def dataset_statistics() -> dict:
    """fractal20220817_data-like magnitudes; gripper passes through (mask false)."""
    action = {
        "mean": [0.0069, 0.0060, -0.0127, -0.0119, 0.0119, 0.0101, 0.4558],
        "std": [0.0694, 0.0588, 0.0744, 0.1311, 0.0859, 0.1341, 0.4974],
        "max": [2.9984, 22.0909, 2.7507, 1.5707, 1.5386, 1.5707, 1.0],
        "min": [-2.0204, -5.4973, -2.0316, -1.5697, -1.5696, -1.5708, 0.0],
        "q01": [-0.2249, -0.1490, -0.2231, -0.3525, -0.4197, -0.4368, 0.0],
        "q99": [0.1788, 0.1432, 0.2187, 0.5837, 0.3524, 0.4473, 1.0],
        "mask": [True] * 6 + [False],
    }
    return {UNNORM_KEY: {"action": action, "proprio": {"mean": [0.0] * 7, "std": [1.0] * 7},
                         "num_transitions": 3786400, "num_trajectories": 87212}}


def config_json(vocab_size: int, pad_id: int) -> dict:
    text_config = {
        "model_type": "llama", "architectures": ["LlamaForCausalLM"], "vocab_size": vocab_size,
        "hidden_size": D, "intermediate_size": LLM["intermediate_size"],
        "num_hidden_layers": LLM["num_hidden_layers"], "num_attention_heads": LLM["num_attention_heads"],
        "num_key_value_heads": LLM["num_key_value_heads"], "hidden_act": "silu",
        "max_position_embeddings": 2048, "rms_norm_eps": LLM["rms_norm_eps"], "rope_theta": LLM["rope_theta"],
        "rope_scaling": None, "attention_bias": False, "mlp_bias": False, "tie_word_embeddings": False,
        "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": pad_id, "torch_dtype": "float32",
    }
    return {
        # What CogACT's train.py writes (draccus TrainConfig dumped to JSON), trimmed to the inference fields.
        "vla": {"vla_id": "prism-dinosiglip-224px+oxe+diffusion", "base_vlm": "prism-dinosiglip-224px+7b",
                "freeze_vision_backbone": False, "freeze_llm_backbone": False, "unfreeze_last_llm_layer": False,
                "data_mix": "oxe_magic_soup_plus_minus", "enable_mixed_precision_training": True},
        "future_action_window_size": DIT_ARGS["future_action_window_size"],
        "past_action_window_size": DIT_ARGS["past_action_window_size"],
        "action_model_type": ACTION_MODEL_TYPE,
        "use_ema": False,
        # project size fields (shared/spec/checkpoint-extensions.md)
        "timm_model_args": TIMM_ARGS,
        "text_config": text_config,
        "action_model_args": DIT_ARGS,
    }


class Gen:
    def __init__(self, seed: int):
        self.g = torch.Generator().manual_seed(seed)

    def rn(self, *shape):
        return torch.randn(*shape, generator=self.g)

    def linear_(self, lin, gain=1.0, bias_std=0.1):
        lin.weight.copy_(gain * self.rn(*lin.weight.shape) / math.sqrt(lin.weight.shape[1]))
        if lin.bias is not None:
            lin.bias.copy_(bias_std * self.rn(*lin.bias.shape))


@torch.no_grad()
def build_llm(g: Gen, vocab_size: int, knobs: dict) -> LlamaForCausalLM:
    cfg = LlamaConfig(vocab_size=vocab_size, tie_word_embeddings=False, **LLM)
    llm = LlamaForCausalLM(cfg).float()
    m = llm.model
    m.embed_tokens.weight.copy_(knobs["embed_std"] * g.rn(vocab_size, D))
    for i, layer in enumerate(m.layers):
        a, f = layer.self_attn, layer.mlp
        for lin in (a.q_proj, a.k_proj):
            g.linear_(lin, gain=knobs["qk_scale"])
        g.linear_(a.v_proj)
        g.linear_(a.o_proj, gain=knobs["writer_scale"][i])
        g.linear_(f.gate_proj)
        g.linear_(f.up_proj)
        g.linear_(f.down_proj, gain=knobs["writer_scale"][i])
        layer.input_layernorm.weight.copy_(1.0 + knobs["norm_spread"] * g.rn(D))
        layer.post_attention_layernorm.weight.copy_(1.0 + knobs["norm_spread"] * g.rn(D))
    m.norm.weight.copy_(1.0 + knobs["norm_spread"] * g.rn(D))
    llm.lm_head.weight.copy_(knobs["lm_head_scale"] * g.rn(vocab_size, D) / math.sqrt(D))
    # As the OFT fixture: early layers write along a few lm_head rows, so the lens is sharp early and blurs later.
    for i, layer in enumerate(m.layers):
        beta = knobs["lens_align"][i]
        if beta:
            rows = torch.randperm(vocab_size, generator=g.g)[: knobs["align_tokens"]]
            h = llm.lm_head.weight[rows]
            h = h / h.norm(dim=1, keepdim=True)
            u = g.rn(len(rows), D)
            u = u / u.norm(dim=1, keepdim=True)
            layer.self_attn.o_proj.weight.add_(beta * h.t() @ u)
    return llm


@torch.no_grad()
def build_dit(g: Gen, knobs: dict) -> DiT:
    """A DiT whose eps is roughly proportional to its input (large learned positions keep the final LayerNorm
    near-linear in x, and final_layer ~ a scaled pseudo-inverse of x_embedder), so the DDIM samples stay
    mostly inside [-1, 1] and clipping does not hide the differences the parity test looks for."""
    dit = DiT(DIT_ARGS)
    for mod in dit.modules():
        if isinstance(mod, torch.nn.Linear):
            g.linear_(mod)
    g.linear_(dit.x_embedder.linear, gain=knobs["dit_x_gain"])
    g.linear_(dit.z_embedder.linear, gain=knobs["dit_cond_gain"])
    dit.z_embedder.uncondition.copy_(g.rn(1, D))
    dit.positional_embedding.copy_(knobs["dit_pos_std"] * g.rn(*dit.positional_embedding.shape))
    for blk in dit.blocks:
        g.linear_(blk.attn.proj, gain=knobs["dit_block_gain"])
        g.linear_(blk.mlp.fc2, gain=knobs["dit_block_gain"])
    wx = dit.x_embedder.linear.weight  # [Dd, 7]
    wx_c = wx - wx.mean(0, keepdim=True)  # LayerNorm removes the mean over the width
    pinv = torch.linalg.pinv(wx_c)  # [7, Dd]
    # Positions orthogonal to the action directions (and centred), so the read-out sees them as no offset.
    pos = dit.positional_embedding
    pos.sub_(pos.mean(1, keepdim=True))
    pos.sub_((wx_c @ pinv @ pos.t()).t())
    fin = dit.final_layer.linear
    fin.weight.copy_(knobs["dit_out_gain"] * knobs["dit_pos_std"] * pinv
                     + knobs["dit_out_noise"] * g.rn(*fin.weight.shape) / math.sqrt(fin.weight.shape[1]))
    fin.bias.copy_(0.05 * g.rn(*fin.bias.shape))
    return dit


@torch.no_grad()
def write_checkpoint(ck: str, knobs: dict) -> dict:
    os.makedirs(os.path.join(ck, "checkpoints"), exist_ok=True)
    tk = build_tokenizer(ck)
    vocab_size = ((tk["size"] + 63) // 64) * 64
    with open(os.path.join(ck, "dataset_statistics.json"), "w") as f:
        json.dump(dataset_statistics(), f, indent=2)
        f.write("\n")
    with open(os.path.join(ck, "config.json"), "w") as f:
        json.dump(config_json(vocab_size, tk["pad_id"]), f, indent=2)
        f.write("\n")
    torch.manual_seed(knobs["seed"])
    g = Gen(knobs["seed"])
    vision = OrderedDict()
    vits = []
    for mid, args, prefix in zip([DINO_ID, SIGLIP_ID], TIMM_ARGS, ["dino_featurizer.", "siglip_featurizer."]):
        vit = build_timm(mid, args).eval()
        randomize_vit(vit, g.g)
        for k, v in vit.state_dict().items():
            vision[prefix + k] = v.contiguous().clone()  # timm's own names: LayerScale stays `gamma`
        vits.append(vit)
    vision_dim = sum(v.embed_dim for v in vits)
    proj = Projector(vision_dim, 4 * vision_dim, D)
    for i in (0, 2, 4):
        g.linear_(proj.projector[i], gain=knobs["proj_gain"])
    llm = build_llm(g, vocab_size, knobs)
    dit = build_dit(g, knobs)
    ema = build_dit(Gen(knobs["seed"] + 1), knobs)  # a different "EMA" copy: loading it by mistake fails
    clone = lambda sd, p="": OrderedDict((p + k, v.contiguous().clone()) for k, v in sd.items())  # noqa: E731
    model = {
        "vision_backbone": vision,
        "projector": clone(proj.state_dict()),
        "llm_backbone": clone(llm.state_dict(), "llm."),
        "action_model": clone(dit.state_dict(), "net."),
        "ema_diffusion": clone(ema.state_dict(), "net."),
    }
    torch.save({"model": model}, os.path.join(ck, "checkpoints", "CogACT-tiny.pt"))
    return {**tk, "vocab_size": vocab_size}


# ================================================================================================================
# running the reference


def load_png(path: str) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


def case_noise(kind: str, fixed: np.ndarray, n: int):
    """(initial noise [n], step-noise callable) for a case."""
    if kind == "fixed":
        rng = SeededNormal(SEED_CASE + 1000)
        return fixed, lambda: torch.from_numpy(rng.normal(n)).reshape(1, -1, 7)
    rng = SeededNormal(SEED_CASE)
    first = rng.normal(n)
    return first, lambda: torch.from_numpy(rng.normal(n)).reshape(1, -1, 7)


@torch.no_grad()
def run_all(ref: CogACTRef, out: str, noises: list[np.ndarray]) -> dict:
    res = {}
    n = ref.horizon * 7
    for i in range(len(OBS)):
        img = load_png(os.path.join(out, f"obs{i}.png"))
        for name, ucfg, sampler, steps, scale, nk in CASES:
            init, step_noise = case_noise(nk, noises[i], n)
            r = ref.predict(img, OBS[i]["instruction"], init, uaor=ucfg, sampler=sampler, steps=steps,
                            scale=scale, step_noise=step_noise)
            r["noise"] = init
            res[(i, name)] = r
    return res


STATS = {}


@torch.no_grad()
def hf_cognition(ref: CogACTRef, inp: dict) -> torch.Tensor:
    """HF's own Llama forward (default causal mask from inputs_embeds), hidden_states[-1] at the last position."""
    o = ref.llm(inputs_embeds=inp["inputs_embeds"], output_hidden_states=True, use_cache=False)
    return o.hidden_states[-1][0, -1]


def check(ref: CogACTRef, res: dict, out: str) -> list[str]:
    problems = []
    gammas = sorted({c[1].gamma for c in CASES if c[1] is not None and c[1].trigger == "entropy"})
    for i in range(len(OBS)):
        off = res[(i, "off")]
        err = float((hf_cognition(ref, off) - off["cognition"]).abs().max())
        STATS[f"obs{i}_hf_cognition_max_abs_err"] = err
        if err > 1e-5:
            problems.append(f"obs{i}: HF cognition differs by {err:.2e}")
        if not torch.equal(res[(i, "none")]["final"], off["final"]) or not np.array_equal(
                res[(i, "none")]["raw"], off["raw"]):
            problems.append(f"obs{i}: none != off")
        raws = np.stack([r["raw"] for (j, _), r in res.items() if j == i])
        STATS[f"obs{i}_fraction_inside_unit"] = float((np.abs(raws) < 1).mean())
        STATS[f"obs{i}_min_gripper_gap"] = float(np.abs(raws[..., 6] - 0.5).min())
        if (np.abs(raws) < 1).mean() < 0.5:
            problems.append(f"obs{i}: most raw samples are clipped")
        if np.abs(raws[..., 6] - 0.5).min() < MARGIN:
            problems.append(f"obs{i}: a gripper value is within {MARGIN} of the 0.5 threshold")
        if off["raw"].std(axis=0).min() < 0.02:
            problems.append(f"obs{i}: raw actions barely vary across steps {off['raw'].std(axis=0)}")
        for a, b in [("off", "no_cfg"), ("off", "ddim5_cfg3"), ("off", "seed"), ("seed", "ddpm100")]:
            d = float(np.abs(res[(i, a)]["raw"] - res[(i, b)]["raw"]).max())
            if d < 1e-2:
                problems.append(f"obs{i}: {a} and {b} give the same sample ({d:.1e})")
        for name, ucfg, *_ in CASES:
            r = res[(i, name)]
            if ucfg is None:
                continue
            for e in r["entropy"][:-1]:
                gap = min(abs(e - g) for g in gammas)
                STATS["min_entropy_gamma_gap"] = min(STATS.get("min_entropy_gamma_gap", 1.0), gap)
                if gap < MARGIN:
                    problems.append(f"obs{i} {name}: entropy {e:.4f} within {MARGIN} of a gamma")
            if ucfg.trigger != "none" and any(r["injected"]):
                d = float(np.abs(r["raw"] - off["raw"]).max())
                if d < 1e-3:
                    problems.append(f"obs{i} {name}: injection does not change the sample ({d:.1e})")
        partial = [n for n, u, *_ in CASES if u is not None and u.trigger == "entropy"
                   and 0 < sum(res[(i, n)]["injected"][1:]) < len(res[(i, n)]["injected"]) - 1]
        if not partial:
            problems.append(f"obs{i}: no entropy case triggers on some but not all layers")
    d01 = float(np.abs(res[(0, "off")]["raw"] - res[(1, "off")]["raw"]).max())
    if d01 < 0.05:
        problems.append(f"samples do not vary across observations: {d01:.3f}")
    return problems


# ================================================================================================================
# optional cross-check against upstream's action_model package (never copied into the project)


@torch.no_grad()
def upstream_check(ref: CogACTRef, res: dict, upstream: str) -> dict:
    sys.path.insert(0, upstream)
    import action_model.gaussian_diffusion as gd  # noqa: F401
    from action_model.action_model import ActionModel

    cfg = ref.dit_cfg
    am = ActionModel(token_size=cfg["token_size"], model_type="DiT-B", in_channels=cfg["in_channels"],
                     future_action_window_size=cfg["future_action_window_size"],
                     past_action_window_size=cfg["past_action_window_size"])
    # swap in a net of the tiny size (the ActionModel constructor only knows DiT-S/B/L)
    from action_model.models import DiT as UpDiT

    am.net = UpDiT(in_channels=cfg["in_channels"], hidden_size=cfg["hidden_size"], depth=cfg["depth"],
                   num_heads=cfg["num_heads"], mlp_ratio=cfg["mlp_ratio"], class_dropout_prob=0.1,
                   token_size=cfg["token_size"], future_action_window_size=cfg["future_action_window_size"],
                   past_action_window_size=0, learn_sigma=False)
    # upstream's LabelEmbedder hard-codes a 4096-wide `uncondition`; the tiny token width is smaller
    am.net.z_embedder.uncondition = torch.nn.Parameter(torch.zeros(1, cfg["token_size"]))
    am.net.load_state_dict(ref.dit.state_dict(), strict=True)
    am.eval()
    stats = {}
    for i in range(len(OBS)):
        for name, _, sampler, steps, scale, nk in CASES:
            if name not in ("off", "ddim5_cfg3", "no_cfg", "ddpm100"):
                continue
            r = res[(i, name)]
            cog = r["cognition"][None, None].float()
            x = torch.from_numpy(np.asarray(r["noise"], np.float32)).reshape(1, ref.horizon, -1)
            using_cfg = scale > 1.0
            if using_cfg:
                unc = am.net.z_embedder.uncondition[None].expand(1, 1, -1)
                kw, fn, x = dict(z=torch.cat([cog, unc]), cfg_scale=scale), am.net.forward_with_cfg, torch.cat([x, x])
            else:
                kw, fn = dict(z=cog), am.net.forward
            if sampler == "ddim":
                am.create_ddim(ddim_step=steps)
                out = am.ddim_diffusion.ddim_sample_loop(fn, x.shape, x, clip_denoised=False, model_kwargs=kw,
                                                         progress=False, device="cpu", eta=0.0)
            else:
                _, step_noise = case_noise(nk, None, ref.horizon * 7)  # the same stream, initial draw done
                real = torch.randn_like

                def fake(t, *a, **k):
                    z = step_noise()
                    return torch.cat([z] * (t.shape[0] // z.shape[0])) if t.shape == x.shape else real(t, *a, **k)

                torch.randn_like = fake
                try:
                    out = am.diffusion.p_sample_loop(fn, x.shape, x, clip_denoised=False, model_kwargs=kw,
                                                     progress=False, device="cpu")
                finally:
                    torch.randn_like = real
            up = out[:1][0].numpy() if using_cfg else out[0].numpy()
            stats[f"obs{i}_{name}_upstream_max_abs_err"] = float(np.abs(up - r["raw"]).max())
    return stats


# ================================================================================================================


def tolist(a):
    return None if a is None else np.asarray(a).tolist()


def ensemble_example(res: dict) -> dict:
    chunks = ["off", "seed", "no_cfg", "ddim5_cfg3"]
    hist = [res[(0, c)]["actions"] for c in chunks]
    horizon, alpha = 2, 0.1
    outs = []
    for t in range(len(hist)):
        window = hist[max(0, t + 1 - horizon): t + 1]
        outs.append(adaptive_ensemble(window, alpha).tolist())
    return {"obs": 0, "chunks": chunks, "horizon": horizon, "alpha": alpha, "outputs": outs}


def generate(out: str, knobs: dict = KNOBS, strict: bool = True, upstream: str | None = None) -> dict:
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.makedirs(out)
    ck = os.path.join(out, "tiny")
    info = write_checkpoint(ck, knobs)
    rng = np.random.default_rng(knobs["seed"] + 7)
    for i, ob in enumerate(OBS):
        w, h = ob["size"]
        img = make_image(rng, max(w, h))[:h, :w]
        Image.fromarray(np.ascontiguousarray(img)).save(os.path.join(out, f"obs{i}.png"), format="PNG", optimize=True)
    resized = Image.open(os.path.join(out, "obs1.png")).convert("RGB").resize((224, 224), Image.BICUBIC)
    resized.save(os.path.join(out, "obs1_resized.png"), format="PNG", optimize=True)

    ref = CogACTRef(ck)  # everything below comes from the files on disk
    assert ref.space_id == info["space_id"]
    n = ref.horizon * 7
    noises = [np.random.default_rng(knobs["seed"] + 100 + i).standard_normal(n).astype(np.float32)
              for i in range(len(OBS))]
    res = run_all(ref, out, noises)
    problems = check(ref, res, out)
    if upstream:
        STATS.update(upstream_check(ref, res, upstream))
        bad = {k: v for k, v in STATS.items() if k.endswith("_upstream_max_abs_err") and v > 1e-5}
        if bad:
            problems.append(f"upstream disagrees: {bad}")
    if problems and strict:
        raise SystemExit("fixture checks failed:\n  " + "\n  ".join(problems))

    obs_docs = []
    for i, ob in enumerate(OBS):
        off = res[(i, "off")]
        cases = []
        for name, ucfg, sampler, steps, scale, nk in CASES:
            r = res[(i, name)]
            cases.append({
                "name": name,
                "uaor": None if ucfg is None else ucfg.to_json(),
                "sampler": sampler, "steps": steps, "guidance": scale,
                "noise": "fixed" if nk == "fixed" else {"seed": SEED_CASE},
                "raw": [[float(x) for x in row] for row in r["raw"]],
                "actions": tolist(r["actions"]),
                "entropy": r["entropy"],
                "injected": r["injected"],
            })
        obs_docs.append({
            "image": f"obs{i}.png",
            "instruction": ob["instruction"],
            "prompt_ids": off["prompt_ids"],
            "L": off["L"],
            "cognition_position": off["cognition_position"],
            "memory_rows": off["memory_rows"],
            "cases": cases,
        })
    s = ref.dit_cfg["diffusion_steps"]
    doc = {
        "checkpoint": "tiny",
        "unnorm_key": UNNORM_KEY,
        "dtype": "float32",
        "horizon": ref.horizon,
        "tokens": {"bos": ref.bos_id, "eos": ref.eos_id, "space": ref.space_id, "pad": info["pad_id"],
                   "vocab_size": info["vocab_size"]},
        "image_transforms": ref.data_configs,
        "schedule": {"alphas_cumprod": np.cumprod(1 - cosine_betas(s)).tolist(),
                     "ddim10": ddim_timesteps(s, 10), "ddim5": ddim_timesteps(s, 5), "ddim7": ddim_timesteps(s, 7),
                     "ddpm100": section_timesteps(s, 100), "ddpm7": section_timesteps(s, 7)},
        "notes": ("raw = the DDIM/DDPM sample before clipping (f32); actions = clip, gripper binarized at 0.5, "
                  "un-normalized with q01/q99 where the mask is true (float64); entropy[i] = Action Entropy of "
                  "layer i's output at the cognition position (last layer included); injected[i] = layer i's FFN "
                  "got the injection; memory_rows = [1, 257) of the LLM input. Noise 'fixed' = "
                  "expected.safetensors obs{i}.noise; {'seed': N} = the first 112 draws of SeededNormal(N) "
                  "(vla-models synth::Rng), DDPM's per-step noise = the following draws, 112 per step."),
        "observations": obs_docs,
        "ensemble": ensemble_example(res),
    }
    with open(os.path.join(out, "expected.json"), "w") as f:
        f.write(dump_json(doc))
    tensors = {}
    for i in range(len(OBS)):
        off = res[(i, "off")]
        tensors[f"obs{i}.noise"] = torch.from_numpy(noises[i]).reshape(ref.horizon, 7)
        tensors[f"obs{i}.cognition"] = off["cognition"]
        tensors[f"obs{i}.patches"] = off["patches"]
    save_file({k: v.contiguous().float() for k, v in tensors.items()}, os.path.join(out, "expected.safetensors"))
    for i in range(len(OBS)):  # the same noise for `vla-serve predict --noise FILE.npy`
        np.save(os.path.join(out, f"obs{i}_noise.npy"), noises[i].reshape(ref.horizon, 7))
    for dp, _, fs in os.walk(out):
        for f in fs:
            os.chmod(os.path.join(dp, f), 0o644)
    size = dir_size(out)
    if strict:
        assert size < MAX_BYTES, size
    return {
        "bytes_total": size,
        "bytes_checkpoint": dir_size(ck),
        "tokens": doc["tokens"],
        "image_transforms": ref.data_configs,
        "problems": problems,
        **STATS,
        **{f"obs{i}": {c["name"]: {"entropy": None if c["entropy"] is None else [round(e, 4) for e in c["entropy"]],
                                   "injected": c["injected"], "raw0": [round(x, 3) for x in c["raw"][0]]}
                       for c in od["cases"]} for i, od in enumerate(obs_docs)},
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=OUT_DIR)
    ap.add_argument("--check", action="store_true", help="regenerate into a temp dir and compare with --out")
    ap.add_argument("--upstream", default=None, help="a microsoft/CogACT checkout to cross-check against")
    ap.add_argument("--explore", default=None, help="JSON knob overrides; print the summary, write to a temp dir")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    if args.explore is not None:
        tmp = tempfile.mkdtemp()
        print(json.dumps(generate(tmp, {**KNOBS, **json.loads(args.explore)}, strict=False, upstream=args.upstream)))
        shutil.rmtree(tmp)
        return
    if args.check:
        tmp = tempfile.mkdtemp()
        generate(tmp, upstream=args.upstream)
        bad = compare_dirs(tmp, args.out)
        shutil.rmtree(tmp)
        print("check:", "OK" if not bad else "\n  ".join(["MISMATCH"] + bad))
        sys.exit(1 if bad else 0)
    print(json.dumps(generate(args.out, upstream=args.upstream)))


if __name__ == "__main__":
    main()
