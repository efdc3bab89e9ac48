"""PyTorch reference for CogACT inference (batch 1), with UaOR hooks.

Ground truth for the Rust `cogact` policy parity tests (tests/fixtures/cogact/). It follows
/work/shared/spec/models/cogact.md and is an independent reimplementation of the upstream
(microsoft/CogACT) inference path, not a copy:

- checkpoint: `checkpoints/*.pt` (exactly one), `torch.load(...)["model"]` holding one state dict per
  component (`vision_backbone`, `projector`, `llm_backbone`, `action_model`; `ema_diffusion` unused);
  `config.json` (`vla.base_vlm`, plus the project's size fields `timm_model_args`, `text_config`,
  `action_model_type` / `action_model_args`), `dataset_statistics.json`;
- preprocessing: timm's own eval transforms for the two registered model ids, made "resize-naive" the
  way Prismatic does it (Resize((224, 224)) with timm's interpolation, then the rest of timm's chain);
- vision: timm ViTs (`dino_featurizer`, `siglip_featurizer`), Prismatic's read-out (second-to-last
  block, patch tokens), DINOv2 channels first; projector `projector.{0,2,4}` with exact GELU;
- prompt `In: What action should the robot take to {instruction.lower()}?\\nOut:` + BOS, then the "▁"
  and `</s>` ids appended unconditionally (looked up in the tokenizer);
- sequence BOS | 256 patches | prompt after BOS | ▁ | </s>, CAUSAL mask, driven layer by layer by
  `uaor_ref.RefDecoder` (transformers' Llama modules) so UaOR can hook in;
- cognition feature = final-norm hidden state at the last position (the `</s>`), f32;
- DiT (own module, upstream names): condition token = timestep embedding + projected cognition,
  16 action tokens, learned positions, pre-LN blocks without adaLN, eps prediction;
- diffusion: cosine (`squaredcos_cap_v2`) 100-step schedule in float64, respaced as upstream
  (DDIM "ddimN" stride, DDPM section counts), DDIM eta 0 / DDPM with the fixed-small variance,
  per-step coefficients cast to f32 before they touch the f32 sample (upstream's _extract_into_tensor);
  classifier-free guidance eps = eps_u + s (eps_c - eps_u) with the learned unconditional vector;
- output: clip to [-1, 1], gripper (dim 6) binarized at 0.5, un-normalized with q01/q99 and the mask
  (no epsilon in the range, upstream's numpy expression).

UaOR (uaor.md): Action Entropy on the cognition token only (N_a = 1, the last position), observation
memory = the 256 projected patches as they enter the LM (positions 1..257).

`SeededNormal` ports vla-models' `rng::Rng` (SplitMix64 + Box-Muller), which the Rust policy uses
for a request's `seed`, so a seed gives the same initial noise in both implementations.
"""

from __future__ import annotations

import glob
import json
import math
import os
import sys
from collections import OrderedDict

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from uaor_ref import RefDecoder, UaorConfig, additive_mask, block_ids_for  # noqa: E402,F401
from vision_fixtures import build as build_timm, prismatic_readout  # noqa: E402

PROMPT_TEMPLATE = "In: What action should the robot take to {}?\nOut:"
DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
# Prismatic registry entry of CogACT's base VLM (the only one CogACT ships with).
BASE_VLMS = {
    "prism-dinosiglip-224px+7b": dict(vision_ids=[DINO_ID, SIGLIP_ID], image_size=224,
                                      arch_specifier="no-align+fused-gelu-mlp", resize="resize-naive"),
}
DIT_SIZES = {
    "DiT-S": dict(depth=6, hidden_size=384, num_heads=4),
    "DiT-B": dict(depth=12, hidden_size=768, num_heads=12),
    "DiT-L": dict(depth=24, hidden_size=1024, num_heads=16),
}
DIT_DEFAULTS = dict(mlp_ratio=4.0, token_size=4096, in_channels=7, future_action_window_size=15,
                    past_action_window_size=0, class_dropout_prob=0.1, learn_sigma=False,
                    diffusion_steps=100, noise_schedule="squaredcos_cap_v2")
GRIPPER_DIM = 6


# ================================================================================================================
# the DiT action model (module names as upstream, so the state dict has the official keys)


class Linear1(nn.Module):
    """A module with one `linear` (upstream's ActionEmbedder / HistoryEmbedder / FinalLayer naming)."""

    def __init__(self, i: int, o: int):
        super().__init__()
        self.linear = nn.Linear(i, o)


class TimestepEmbedder(nn.Module):
    def __init__(self, d: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d), nn.SiLU(), nn.Linear(d, d))

    def sinusoid(self, t: torch.Tensor) -> torch.Tensor:
        """[N] -> [N, 256]: cos first, frequencies exp(-ln(1e4) i / 128), all f32."""
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32) / half)
        a = t.float()[:, None] * freqs[None]
        return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)

    def forward(self, t):
        return self.mlp(self.sinusoid(t))


class ConditionEmbedder(nn.Module):
    """Upstream's LabelEmbedder at inference: Linear(token -> D) plus the learned `uncondition` [1, token]."""

    def __init__(self, token: int, d: int, with_uncondition: bool):
        super().__init__()
        self.linear = nn.Linear(token, d)
        if with_uncondition:
            self.uncondition = nn.Parameter(torch.zeros(1, token))


class DiTBlock(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: float):
        from timm.models.vision_transformer import Attention, Mlp

        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(d, num_heads=heads, qkv_bias=True)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(in_features=d, hidden_features=int(d * mlp_ratio), act_layer=lambda: nn.GELU(approximate="tanh"))

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class DiT(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        assert cfg["past_action_window_size"] == 0 and not cfg["learn_sigma"], cfg
        d, c = cfg["hidden_size"], cfg["in_channels"]
        self.cfg = cfg
        self.history_embedder = Linear1(c, d)  # unused at inference, present in the checkpoint
        self.x_embedder = Linear1(c, d)
        self.t_embedder = TimestepEmbedder(d)
        self.z_embedder = ConditionEmbedder(cfg["token_size"], d, cfg["class_dropout_prob"] > 0)
        n_pos = cfg["future_action_window_size"] + cfg["past_action_window_size"] + 2
        self.positional_embedding = nn.Parameter(torch.zeros(n_pos, d))
        self.blocks = nn.ModuleList([DiTBlock(d, cfg["num_heads"], cfg["mlp_ratio"]) for _ in range(cfg["depth"])])
        self.final_layer = Linear1(d, c)
        self.final_layer.norm_final = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)

    def forward(self, x, t, z):
        """x [N, T, C], t [N] (original step index), z [N, 1, token] -> eps [N, T, C]."""
        h = torch.cat([self.t_embedder(t)[:, None] + self.z_embedder.linear(z), self.x_embedder.linear(x)], dim=1)
        h = h + self.positional_embedding
        for blk in self.blocks:
            h = blk(h)
        return self.final_layer.linear(self.final_layer.norm_final(h))[:, 1:]

    def guided_eps(self, x, t_orig: int, cond, scale: float):
        """CFG when scale > 1: conditional and unconditional halves share x; else the conditional eps."""
        B = x.shape[0]
        if scale <= 1.0:
            return self.forward(x, torch.full((B,), t_orig), cond)
        unc = self.z_embedder.uncondition[None].expand(B, 1, -1)
        out = self.forward(torch.cat([x, x]), torch.full((2 * B,), t_orig), torch.cat([cond, unc]))
        e_c, e_u = out[:B], out[B:]
        return e_u + scale * (e_c - e_u)


def dit_config(cfg_json: dict, action_model_type: str | None) -> dict:
    name = action_model_type or cfg_json.get("action_model_type")
    cfg = dict(DIT_DEFAULTS)
    if name in DIT_SIZES:
        cfg.update(DIT_SIZES[name])
    cfg.update(cfg_json.get("action_model_args") or {})
    assert "depth" in cfg, f"unknown DiT size {name!r} and no action_model_args"
    return cfg


# ================================================================================================================
# diffusion: schedule, respacing, DDIM / DDPM steps


def cosine_betas(n: int) -> np.ndarray:
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return np.array([min(1 - f((i + 1) / n) / f(i / n), 0.999) for i in range(n)], dtype=np.float64)


def ddim_timesteps(n: int, steps: int) -> list[int]:
    """Upstream's "ddimN": the first integer stride whose range(0, n, stride) has N entries."""
    if steps == 1:
        return [50]
    for stride in range(1, n):
        if len(range(0, n, stride)) == steps:
            return list(range(0, n, stride))
    raise ValueError(f"cannot create exactly {steps} steps with an integer stride")


def section_timesteps(n: int, steps: int) -> list[int]:
    """Upstream's section-count respacing with one section (DDPM)."""
    frac = 1 if steps <= 1 else (n - 1) / (steps - 1)
    cur, out = 0.0, []
    for _ in range(steps):
        out.append(round(cur))
        cur += frac
    return sorted(set(out))


class Respaced:
    """The respaced chain: betas recomputed from the kept cumulative alphas, float64 tables."""

    def __init__(self, base_betas: np.ndarray, keep: list[int]):
        ac_base = np.cumprod(1.0 - base_betas)
        last, betas, self.timestep_map = 1.0, [], []
        for i, a in enumerate(ac_base):
            if i in set(keep):
                betas.append(1 - a / last)
                last = a
                self.timestep_map.append(i)
        b = np.array(betas, dtype=np.float64)
        self.n = len(b)
        self.ac = np.cumprod(1.0 - b)
        self.ac_prev = np.append(1.0, self.ac[:-1])
        self.sqrt_recip = np.sqrt(1.0 / self.ac)
        self.sqrt_recipm1 = np.sqrt(1.0 / self.ac - 1)
        pv = b * (1.0 - self.ac_prev) / (1.0 - self.ac)
        self.log_var = np.log(np.append(pv[1], pv[1:])) if self.n > 1 else np.array([])
        self.coef1 = b * np.sqrt(self.ac_prev) / (1.0 - self.ac)
        self.coef2 = (1.0 - self.ac_prev) * np.sqrt(1.0 - b) / (1.0 - self.ac)


def c32(v: float) -> torch.Tensor:
    """A float64 table entry as the f32 scalar tensor upstream multiplies with."""
    return torch.tensor(float(v), dtype=torch.float64).float()


def x0_from_eps(s: Respaced, k: int, x, eps):
    return c32(s.sqrt_recip[k]) * x - c32(s.sqrt_recipm1[k]) * eps


def ddim_step(s: Respaced, k: int, x, eps):
    x0 = x0_from_eps(s, k, x, eps)
    eps2 = (c32(s.sqrt_recip[k]) * x - x0) / c32(s.sqrt_recipm1[k])
    abp = c32(s.ac_prev[k])
    sigma = torch.zeros(())  # eta = 0
    return x0 * torch.sqrt(abp) + torch.sqrt(1 - abp - sigma ** 2) * eps2


def ddpm_step(s: Respaced, k: int, x, eps, noise):
    x0 = x0_from_eps(s, k, x, eps)
    mean = c32(s.coef1[k]) * x0 + c32(s.coef2[k]) * x
    if k == 0:
        return mean
    return mean + torch.exp(0.5 * c32(s.log_var[k])) * noise


@torch.no_grad()
def sample(dit: DiT, cond, noise, sampler: str = "ddim", steps: int = 10, scale: float = 1.5, step_noise=None):
    """cond [B, 1, token] f32, noise [B, T, C] -> the raw sample [B, T, C] (before clipping)."""
    n = dit.cfg["diffusion_steps"]
    assert dit.cfg["noise_schedule"] == "squaredcos_cap_v2"
    keep = ddim_timesteps(n, steps) if sampler == "ddim" else section_timesteps(n, steps)
    s = Respaced(cosine_betas(n), keep)
    x = noise
    for k in reversed(range(s.n)):
        eps = dit.guided_eps(x, s.timestep_map[k], cond, scale)
        x = ddim_step(s, k, x, eps) if sampler == "ddim" else ddpm_step(s, k, x, eps, step_noise())
    return x


# ================================================================================================================
# the seeded noise of the Rust side


class SeededNormal:
    """vla-models `rng::Rng`: SplitMix64 from seed ^ 0x5EED0FC0FFEE, Box-Muller cosine branch, f32."""

    M = (1 << 64) - 1

    def __init__(self, seed: int):
        self.s = (seed ^ 0x5EED0FC0FFEE) & self.M

    def _u64(self) -> int:
        self.s = (self.s + 0x9E3779B97F4A7C15) & self.M
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & self.M
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & self.M
        return z ^ (z >> 31)

    def _uniform(self) -> float:
        return ((self._u64() >> 11) + 0.5) / float(1 << 53)

    def normal(self, n: int) -> np.ndarray:
        out = []
        for _ in range(n):
            u1, u2 = self._uniform(), self._uniform()
            out.append(math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2))
        return np.array(out, dtype=np.float64).astype(np.float32)


# ================================================================================================================
# numerics shared with upstream's numpy code


def postprocess(raw: np.ndarray, stats: dict) -> tuple[np.ndarray, np.ndarray]:
    """raw [T, 7] f32 -> (un-normalized f64 actions, normalized f32 after clip + gripper binarization)."""
    a = np.clip(np.asarray(raw, dtype=np.float32), -1, 1)
    a[:, GRIPPER_DIM] = np.where(a[:, GRIPPER_DIM] < 0.5, 0, 1)
    low, high = np.array(stats["q01"]), np.array(stats["q99"])
    mask = stats.get("mask", np.ones_like(low, dtype=bool))
    return np.where(mask, 0.5 * (a + 1) * (high - low) + low, a), a


# ================================================================================================================
# checkpoint loading


def sub_state(sd: dict, prefix: str) -> "OrderedDict[str, torch.Tensor]":
    return OrderedDict((k[len(prefix):], v) for k, v in sd.items() if k.startswith(prefix))


class Projector(nn.Module):
    """Prismatic's FusedMLPProjector: keys `projector.{0,2,4}`."""

    def __init__(self, vision_dim: int, hidden: int, llm_dim: int):
        super().__init__()
        self.projector = nn.Sequential(nn.Linear(vision_dim, hidden), nn.GELU(), nn.Linear(hidden, llm_dim),
                                       nn.GELU(), nn.Linear(llm_dim, llm_dim))

    def forward(self, x):
        return self.projector(x)


def find_checkpoint(ckpt_dir: str) -> str:
    hits = sorted(glob.glob(os.path.join(ckpt_dir, "checkpoints", "*.pt")))
    assert len(hits) == 1, f"need exactly one checkpoints/*.pt, found {hits}"
    return hits[0]


def image_transforms(vits, size: int):
    """timm's eval transform per backbone, Prismatic's resize-naive: Resize((size, size)) + timm's tail."""
    import timm
    from torchvision.transforms import Compose, Resize

    out, cfgs = [], []
    for vit in vits:
        data_cfg = timm.data.resolve_model_data_config(vit)
        data_cfg["input_size"] = (3, size, size)
        tf = timm.data.create_transform(**data_cfg, is_training=False)
        assert isinstance(tf, Compose) and isinstance(tf.transforms[0], Resize), tf
        out.append(Compose([Resize((size, size), interpolation=tf.transforms[0].interpolation), *tf.transforms[1:]]))
        cfgs.append({k: data_cfg[k] for k in ("interpolation", "mean", "std")})
    return out, cfgs


class CogACTRef:
    """The whole CogACT policy, loaded from an official-layout directory."""

    def __init__(self, ckpt_dir: str, unnorm_key: str | None = None, action_model_type: str | None = None):
        from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

        with open(os.path.join(ckpt_dir, "config.json")) as f:
            self.config = cfg = json.load(f)
        base = BASE_VLMS[cfg["vla"]["base_vlm"]]
        with open(os.path.join(ckpt_dir, "dataset_statistics.json")) as f:
            norm_stats = json.load(f)
        if unnorm_key is None:
            assert len(norm_stats) == 1, f"several unnorm keys, pick one of {list(norm_stats)}"
            unnorm_key = next(iter(norm_stats))
        self.action_stats = norm_stats[unnorm_key]["action"]
        self.pt_path = find_checkpoint(ckpt_dir)
        model = torch.load(self.pt_path, map_location="cpu", weights_only=True)["model"]
        for part in ("vision_backbone", "projector", "llm_backbone", "action_model"):
            assert part in model, f"{part} missing from the checkpoint"

        # --- vision
        margs = cfg.get("timm_model_args") or [{"img_size": base["image_size"]}] * 2
        self.vits = []
        for mid, args, prefix in zip(base["vision_ids"], margs, ["dino_featurizer.", "siglip_featurizer."]):
            vit = build_timm(mid, dict(args)).float().eval()
            vit.load_state_dict(sub_state(model["vision_backbone"], prefix), strict=True)
            self.vits.append(vit)
        self.readouts = [prismatic_readout(v) for v in self.vits]
        self.transforms, self.data_configs = image_transforms(self.vits, base["image_size"])
        self.num_patches = self.vits[0].patch_embed.num_patches

        # --- LLM (transformers' Llama modules) driven layer by layer by RefDecoder
        tc = dict(cfg["text_config"])
        tc.pop("model_type", None)
        lcfg = LlamaConfig(**tc)
        lcfg._attn_implementation = "eager"
        self.llm = LlamaForCausalLM(lcfg).float().eval()
        self.llm.load_state_dict(sub_state(model["llm_backbone"], "llm."), strict=True)
        self.dec = RefDecoder(self.llm)
        self.d = lcfg.hidden_size

        # --- projector
        p = model["projector"]
        vision_dim = sum(v.embed_dim for v in self.vits)
        self.projector = Projector(vision_dim, p["projector.0.weight"].shape[0], self.d).eval()
        self.projector.load_state_dict(p, strict=True)

        # --- action model (`net.*`; `net.history_embedder` loaded but unused)
        self.dit_cfg = dit_config(cfg, action_model_type)
        self.dit = DiT(self.dit_cfg).eval()
        self.dit.load_state_dict(sub_state(model["action_model"], "net."), strict=True)
        self.horizon = self.dit_cfg["future_action_window_size"] + 1

        # --- tokenizer: ids looked up, never hard-coded
        self.tokenizer = PreTrainedTokenizerFast(tokenizer_file=os.path.join(ckpt_dir, "tokenizer.json"))
        self.bos_id = self.tokenizer.convert_tokens_to_ids("<s>")
        self.eos_id = self.tokenizer.convert_tokens_to_ids("</s>")
        self.space_id = self.tokenizer.convert_tokens_to_ids("\u2581")

    # ------------------------------------------------------------------------------------------------------------
    def prompt_ids(self, instruction: str) -> list[int]:
        """BOS + prompt tokens + "▁" + "</s>" (the cognition token), as upstream's predict_action."""
        msg = f"What action should the robot take to {instruction.lower()}?".replace("<image>", "").strip()
        text = f"In: {msg}\nOut: ".rstrip()
        ids = list(self.tokenizer(text, add_special_tokens=True)["input_ids"])
        assert ids[0] == self.bos_id, ids
        return ids + [self.space_id, self.eos_id]

    def pixel_values(self, image_u8: np.ndarray) -> list[torch.Tensor]:
        from PIL import Image

        pil = Image.fromarray(np.asarray(image_u8, dtype=np.uint8))
        return [tf(pil)[None] for tf in self.transforms]

    @torch.no_grad()
    def build_inputs(self, image_u8: np.ndarray, instruction: str) -> dict:
        pix = self.pixel_values(image_u8)
        feats = [ro(x) for ro, x in zip(self.readouts, pix)]
        patches = self.projector(torch.cat(feats, dim=2))  # [1, 256, d]
        ids = self.prompt_ids(instruction)
        emb = self.llm.model.embed_tokens(torch.tensor([ids]))
        x = torch.cat([emb[:, :1], patches, emb[:, 1:]], dim=1).contiguous()
        L = x.shape[1]
        return {"pixel_values": pix, "features": feats, "patches": patches[0], "prompt_ids": ids,
                "inputs_embeds": x, "L": L, "cognition_position": L - 1, "memory_rows": [1, 1 + self.num_patches]}

    @torch.no_grad()
    def cognition(self, inp: dict, uaor: UaorConfig | None = None):
        x, L = inp["inputs_embeds"], inp["L"]
        m0, m1 = inp["memory_rows"]
        out = self.dec.forward(x, additive_mask(block_ids_for("causal", 1, L), [L]), [L], uaor=uaor,
                               action_positions=[[L - 1]], memories=[x[0, m0:m1].clone()])
        return out

    @torch.no_grad()
    def predict(self, image_u8, instruction: str, noise: np.ndarray, uaor: UaorConfig | None = None,
                sampler: str = "ddim", steps: int = 10, scale: float = 1.5, step_noise=None) -> dict:
        inp = self.build_inputs(image_u8, instruction)
        out = self.cognition(inp, uaor)
        cog = out.final[:, -1:].float()  # [1, 1, d]
        x = torch.as_tensor(np.asarray(noise, dtype=np.float32)).reshape(1, self.horizon, -1)
        raw = sample(self.dit, cog, x, sampler, steps, scale, step_noise)[0].numpy()
        actions, normalized = postprocess(raw, self.action_stats)
        return {
            **inp,
            "final": out.final[0],
            "cognition": cog[0, 0],
            "raw": raw,
            "normalized_actions": normalized,
            "actions": actions,
            "entropy": None if out.entropy is None else out.entropy[0].tolist(),
            "injected": None if out.injected is None else out.injected[0].tolist(),
        }


def adaptive_ensemble(chunks: list[np.ndarray], alpha: float = 0.1) -> np.ndarray:
    """SimplerEnv's adaptive ensemble over the given history (oldest first) of [T, 7] chunks."""
    n = len(chunks)
    preds = np.stack([c[n - 1 - j] for j, c in enumerate(chunks)])  # entry n-1 of the oldest ... entry 0 of newest
    ref = preds[-1]
    cos = (preds * ref).sum(1) / (np.linalg.norm(preds, axis=1) * np.linalg.norm(ref) + 1e-7)
    w = np.exp(alpha * cos)
    w = w / w.sum()
    return (w[:, None] * preds).sum(0)
