"""PyTorch reference for π0 inference (PaliGemma prefix + flow-matching action expert) with UaOR.

Follows /work/shared/spec/models/pi0.md (openpi 15a9616's PyTorch model, read, not copied):
- images resized with padding to 224 (PIL bilinear, black pad), uint8 -> x/255*2-1; missing cameras
  are zero images with mask false;
- HF `SiglipVisionModel` (post_layernorm applied) -> `multi_modal_projector.linear`, no 1/sqrt(d);
- prompt: strip, "_"/"\n" -> " ", BOS + ids + ids("\n"), right-padded with 0 to max_token_len;
  text embeddings x sqrt(width), image tokens unscaled;
- Gemma layers written out here ((1+w) RMSNorm in f32, rotate-half RoPE over head_dim, MQA,
  eager softmax in f32, masked logits + -2.3819763e38, tanh-GELU gated MLP);
- prefix [img0|img1|img2|text] bidirectional over real tokens, positions cumsum(pad)-1, KV cache
  kept; the suffix (state token + horizon action tokens, att mask [1, 1, 0...]) runs through the
  expert against the cached prefix K/V (never appended) in every Euler step, t 1 -> 0 in f32;
- z-score un-normalization with std + 1e-6 (std padded with 1, mean with 0), sliced to the robot dims.
UaOR (uaor.md): entropy on the last real prefix token, next-layer FFN injection in the prefix pass
only, memory = the active cameras' projector outputs; magnitude match over the sample's real rows.

`joint_velocity` is a second, independent formulation of one denoising step (openpi's training-style
joint forward: both towers per layer, Q/K/V concatenated, one 2-D mask from the cumsum rule); the
fixture generator checks the cached path against it.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file
from tokenizers import Tokenizer
from transformers import SiglipVisionConfig, SiglipVisionModel

from cogact_ref import SeededNormal
from uaor_ref import UaorConfig, entropy_of_logits, rotate_half

ROOT = "paligemma_with_expert."
LM = ROOT + "paligemma.model.language_model."
EXPERT = ROOT + "gemma_expert.model."
VISION = ROOT + "paligemma.model.vision_tower.vision_model."
PROJ = ROOT + "paligemma.model.multi_modal_projector.linear."
MASKED = -2.3819763e38
CAMERAS = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
OFFICIAL = {
    "gemma_2b": dict(width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": dict(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
}


def resize_with_pad(img: Image.Image, size: int) -> Image.Image:
    """openpi_client.image_tools' PIL path: keep aspect (int-truncated sides), bilinear, centred, black."""
    w, h = img.size
    if (w, h) == (size, size):
        return img
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    resized = img.resize((rw, rh), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (size, size), 0)
    canvas.paste(resized, (max(0, int((size - rw) / 2)), max(0, int((size - rh) / 2))))
    return canvas


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """[B] f32 -> [B, dim] f32: sin then cos of 2*pi*t/period, periods 4e-3 * 1000^linspace(0,1), in f64."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = 4e-3 * (4.0 / 4e-3) ** fraction
    scale = 1.0 / period * 2 * math.pi
    x = scale[None, :] * t[:, None]
    return torch.cat([torch.sin(x), torch.cos(x)], dim=1).to(torch.float32)


def rms(x: torch.Tensor, w: torch.Tensor, eps: float) -> torch.Tensor:
    xf = x.float()
    out = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)
    return (out * (1.0 + w.float())).type_as(x)


class Gemma:
    """One tower's layers from a flat state dict (prefix `p`)."""

    def __init__(self, sd: dict, p: str, v: dict, eps: float, theta: float, device="cpu"):
        self.sd, self.p, self.v, self.eps = sd, p, v, eps
        hd = v["head_dim"]
        # computed on the CPU, then moved (the same values on every device)
        self.inv_freq = (1.0 / (theta ** (torch.arange(0, hd, 2, dtype=torch.int64).float() / hd))).to(device)

    def w(self, name):
        return self.sd[self.p + name]

    def lin(self, x, name):
        return x @ self.w(name + ".weight").T

    def rope(self, x, pos):
        freqs = pos[:, None].float() * self.inv_freq[None, :]
        emb = torch.cat([freqs, freqs], -1)
        return x * emb.cos() + rotate_half(x) * emb.sin()

    def qkv(self, l, x, pos):
        """x [S, width] (normed) -> q [H, S, hd], k, v [KV, S, hd] after RoPE."""
        v = self.v
        S = x.shape[0]
        b = f"layers.{l}.self_attn."
        q = self.lin(x, b + "q_proj").view(S, v["num_heads"], v["head_dim"]).transpose(0, 1)
        k = self.lin(x, b + "k_proj").view(S, v["num_kv_heads"], v["head_dim"]).transpose(0, 1)
        val = self.lin(x, b + "v_proj").view(S, v["num_kv_heads"], v["head_dim"]).transpose(0, 1)
        return self.rope(q, pos), self.rope(k, pos), val

    def attend(self, q, k, v, allowed):
        """q [H,S,hd], k/v [KV,T,hd], allowed [S,T] bool -> [S, H*hd]."""
        rep = q.shape[0] // k.shape[0]
        k, v = k.repeat_interleave(rep, 0), v.repeat_interleave(rep, 0)
        scores = q @ k.transpose(1, 2) * (q.shape[-1] ** -0.5)
        scores = scores + torch.where(allowed, 0.0, MASKED)[None]
        p = torch.softmax(scores, dim=-1, dtype=torch.float32).to(q.dtype)
        return (p @ v).transpose(0, 1).reshape(q.shape[1], -1)

    def mlp(self, l, x):
        b = f"layers.{l}.mlp."
        return self.lin(F.gelu(self.lin(x, b + "gate_proj"), approximate="tanh") * self.lin(x, b + "up_proj"), b + "down_proj")

    def norm(self, l, which, x):
        return rms(x, self.w(f"layers.{l}.{which}.weight"), self.eps)

    def final(self, x):
        return rms(x, self.w("norm.weight"), self.eps)


def allowed_2d(pad: torch.Tensor, att: torch.Tensor) -> torch.Tensor:
    """openpi's make_att_2d_masks for one sample: c = cumsum(att); i sees j iff c[j] <= c[i], both real."""
    c = torch.cumsum(att, 0)
    return (c[None, :] <= c[:, None]) & pad[None, :] & pad[:, None]


class Pi0Ref:
    def __init__(self, ckpt: str, overrides: dict | None = None, device: str | torch.device = "cpu"):
        """`device`: where the weights, the vision tower and every tensor of the forward live (f32 always);
        the actions come back through `.cpu()`."""
        self.device = torch.device(device)
        self.cfg = json.load(open(os.path.join(ckpt, "config.json")))
        sd = {k: v.float() for k, v in load_file(os.path.join(ckpt, "model.safetensors")).items()}
        if any(k.startswith("model." + ROOT) for k in sd):  # LeRobot layout
            sd = {k[len("model."):]: v for k, v in sd.items() if k.startswith("model.")}
        sd = {k: v.to(self.device) for k, v in sd.items()}  # a no-op on the CPU
        if LM + "embed_tokens.weight" not in sd:  # the converter keeps the tied matrix as lm_head
            sd[LM + "embed_tokens.weight"] = sd[ROOT + "paligemma.lm_head.weight"]
        for k, v in (overrides or {}).items():
            sd[k] = v.to(self.device) if torch.is_tensor(v) else v
        self.sd = sd
        c = self.cfg
        variants = {**OFFICIAL, **c.get("variants", {})}
        self.vl, self.ve = variants[c.get("paligemma_variant", "gemma_2b")], variants[c.get("action_expert_variant", "gemma_300m")]
        eps, theta = c.get("rms_norm_eps", 1e-6), c.get("rope_theta", 10000.0)
        self.lm = Gemma(sd, LM, self.vl, eps, theta, self.device)
        self.ex = Gemma(sd, EXPERT, self.ve, eps, theta, self.device)
        self.A, self.H = c.get("action_dim", 32), c.get("action_horizon", 50)
        self.max_len = c.get("max_token_len", 48)
        vc = SiglipVisionConfig(**c["vision_config"], vision_use_head=False)
        tower = SiglipVisionModel(vc)
        vm = getattr(tower, "vision_model", tower)
        missing, unexpected = vm.load_state_dict({k[len(VISION):]: v for k, v in sd.items() if k.startswith(VISION)}, strict=False)
        assert not missing and not unexpected, (missing, unexpected)
        self.tower = tower.to(self.device).eval()
        self.image_size, self.patches = vc.image_size, (vc.image_size // vc.patch_size) ** 2
        self.tok = Tokenizer.from_file(os.path.join(ckpt, "tokenizer.json"))
        asset = c["asset_id"]
        ns = json.load(open(os.path.join(ckpt, "assets", asset, "norm_stats.json")))["norm_stats"]
        self.state_mean, self.state_std = np.asarray(ns["state"]["mean"]), np.asarray(ns["state"]["std"])
        self.act_mean, self.act_std = np.asarray(ns["actions"]["mean"]), np.asarray(ns["actions"]["std"])
        self.out_dim = c.get("output_action_dim", len(self.act_mean))

    # ----------------------------------------------------------------------------------- inputs

    def tokenize(self, prompt: str):
        cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
        bos = self.tok.token_to_id("<bos>")
        ids = self.tok.encode(cleaned, add_special_tokens=True).ids
        if not ids or ids[0] != bos:
            ids = [bos] + ids
        ids = (ids + self.tok.encode("\n", add_special_tokens=False).ids)[: self.max_len]
        n = len(ids)
        return ids + [0] * (self.max_len - n), n

    def pixels(self, img: Image.Image) -> torch.Tensor:
        arr = np.asarray(resize_with_pad(img.convert("RGB"), self.image_size)).astype(np.float32) / 255.0 * 2.0 - 1.0
        return torch.from_numpy(arr).permute(2, 0, 1)[None].to(self.device)

    def normalize_state(self, state) -> torch.Tensor:
        s = np.asarray(state, dtype=np.float32)
        z = (s - self.state_mean[: len(s)]) / (self.state_std[: len(s)] + 1e-6)
        return torch.from_numpy(np.pad(z, (0, self.A - len(s))).astype(np.float32)).to(self.device)

    # ----------------------------------------------------------------------------------- prefix

    @torch.no_grad()
    def prefix(self, images: list, prompt: str, uaor: UaorConfig | None = None):
        d = self.vl["width"]
        dev = self.device
        cams, pad = [], []
        for k in range(len(CAMERAS)):
            if k < len(images):
                feats = self.tower(pixel_values=self.pixels(images[k])).last_hidden_state[0]
                cams.append(feats @ self.sd[PROJ + "weight"].T + self.sd[PROJ + "bias"])
                pad += [True] * self.patches
            else:  # masked camera: its tokens are never attended to (zero image upstream)
                cams.append(torch.zeros(self.patches, d, device=dev))
                pad += [False] * self.patches
        ids, n_text = self.tokenize(prompt)
        text = self.sd[LM + "embed_tokens.weight"][torch.tensor(ids, device=dev)] * math.sqrt(d)
        pad += [j < n_text for j in range(len(ids))]
        x = torch.cat(cams + [text], 0)
        pad = torch.tensor(pad, device=dev)
        pos = torch.cumsum(pad.long(), 0) - 1
        allowed = allowed_2d(pad, torch.zeros(len(pad), dtype=torch.long, device=dev))
        memory = torch.cat(cams[: len(images)], 0)
        action_pos = len(CAMERAS) * self.patches + n_text - 1
        real = pad.nonzero()[:, 0]
        L = self.vl["depth"]
        entropy, marks = [None] * L, [False] * L
        kv = []
        for l in range(L):
            h = self.lm.norm(l, "input_layernorm", x)
            q, k, v = self.lm.qkv(l, h, pos)
            kv.append((k, v))
            x = x + self.lm.lin(self.lm.attend(q, k, v, allowed), f"layers.{l}.self_attn.o_proj")
            h = self.lm.norm(l, "post_attention_layernorm", x)
            f = self.lm.mlp(l, h)
            if uaor is not None and marks[l]:
                g = h @ memory.T @ memory  # phi = identity, no scale
                c = f[real].abs().mean() / (g[real].abs().mean() + 1e-6)
                f = (1 - uaor.alpha) * f + uaor.alpha * c * g
            x = x + f
            if uaor is not None:
                z = self.lm.final(x[action_pos : action_pos + 1]) @ self.sd[LM + "embed_tokens.weight"].T
                u = float(entropy_of_logits(z, uaor.top_k).mean())
                entropy[l] = u
                fire = l + 1 < L and uaor.trigger != "none" and (uaor.trigger == "all" or u > uaor.gamma)
                if fire:
                    marks[l + 1] = True
        return dict(hidden=self.lm.final(x), kv=kv, pad=pad, ids=ids, n_text=n_text, action_pos=action_pos,
                    entropy=entropy if uaor else None, injected=marks if uaor else None, memory=memory)

    # ----------------------------------------------------------------------------------- suffix

    def embed_suffix(self, state, x_t, t):
        sd = self.sd
        lin = lambda x, n: x @ sd[n + ".weight"].T + sd[n + ".bias"]  # noqa: E731
        state_emb = lin(state[None], "state_proj")
        a = lin(x_t, "action_in_proj")
        te = time_embedding(t.reshape(1), self.ve["width"]).expand(a.shape[0], -1)
        fused = lin(F.silu(lin(torch.cat([a, te], 1), "action_time_mlp_in")), "action_time_mlp_out")
        return torch.cat([state_emb, fused], 0)

    @torch.no_grad()
    def velocity(self, pre, state, x_t, t):
        """Cached path: suffix queries over [cached prefix K/V ++ suffix K/V], cache untouched."""
        pad = pre["pad"]
        P, S = len(pad), 1 + self.H
        y = self.embed_suffix(state, x_t, t)
        pos = int(pad.sum()) + torch.arange(S, device=pad.device)
        suffix_att = torch.tensor([1, 1] + [0] * (self.H - 1), device=pad.device)
        c = torch.cumsum(suffix_att, 0)
        allowed = torch.cat([pad[None, :].expand(S, P), c[None, :] <= c[:, None]], 1)
        for l in range(self.ve["depth"]):
            h = self.ex.norm(l, "input_layernorm", y)
            q, k, v = self.ex.qkv(l, h, pos)
            pk, pv = pre["kv"][l]
            o = self.ex.attend(q, torch.cat([pk, k], 1), torch.cat([pv, v], 1), allowed)
            y = y + self.ex.lin(o, f"layers.{l}.self_attn.o_proj")
            y = y + self.ex.mlp(l, self.ex.norm(l, "post_attention_layernorm", y))
        out = self.ex.final(y)[1:]
        return out @ self.sd["action_out_proj.weight"].T + self.sd["action_out_proj.bias"]

    @torch.no_grad()
    def joint_velocity(self, images, prompt, state, x_t, t):
        """Training-style joint forward of both towers (UaOR off): an independent check of `velocity`."""
        pre = self.prefix(images, prompt)
        pad_p = pre["pad"]
        d = self.vl["width"]
        # Rebuild the prefix input the same way `prefix` does.
        x = []
        for k in range(len(CAMERAS)):
            if k < len(images):
                feats = self.tower(pixel_values=self.pixels(images[k])).last_hidden_state[0]
                x.append(feats @ self.sd[PROJ + "weight"].T + self.sd[PROJ + "bias"])
            else:
                x.append(torch.zeros(self.patches, d, device=self.device))
        x.append(self.sd[LM + "embed_tokens.weight"][torch.tensor(pre["ids"], device=self.device)] * math.sqrt(d))
        x = torch.cat(x, 0)
        y = self.embed_suffix(state, x_t, t)
        P, S = x.shape[0], y.shape[0]
        dev = self.device
        pad = torch.cat([pad_p, torch.ones(S, dtype=torch.bool, device=dev)])
        att = torch.cat([torch.zeros(P, dtype=torch.long, device=dev), torch.tensor([1, 1] + [0] * (self.H - 1), device=dev)])
        allowed = allowed_2d(pad, att)
        pos = torch.cumsum(pad.long(), 0) - 1
        for l in range(self.vl["depth"]):
            hx, hy = self.lm.norm(l, "input_layernorm", x), self.ex.norm(l, "input_layernorm", y)
            qx, kx, vx = self.lm.qkv(l, hx, pos[:P])
            qy, ky, vy = self.ex.qkv(l, hy, pos[P:])
            o = self.lm.attend(torch.cat([qx, qy], 1), torch.cat([kx, ky], 1), torch.cat([vx, vy], 1), allowed)
            x = x + self.lm.lin(o[:P], f"layers.{l}.self_attn.o_proj")
            y = y + self.ex.lin(o[P:], f"layers.{l}.self_attn.o_proj")
            x = x + self.lm.mlp(l, self.lm.norm(l, "post_attention_layernorm", x))
            y = y + self.ex.mlp(l, self.ex.norm(l, "post_attention_layernorm", y))
        out = self.ex.final(y)[1:]
        return out @ self.sd["action_out_proj.weight"].T + self.sd["action_out_proj.bias"]

    # ----------------------------------------------------------------------------------- sampling

    @torch.no_grad()
    def sample(self, pre, state, noise, steps):
        dt = torch.tensor(-1.0 / steps, dtype=torch.float32, device=noise.device)
        t = torch.tensor(1.0, dtype=torch.float32, device=noise.device)
        x = noise
        while t >= -dt / 2:
            x = x + dt * self.velocity(pre, state, x, t)
            t = t + dt
        return x

    def unnormalize(self, x: torch.Tensor) -> np.ndarray:
        a = x.cpu().numpy()
        mean = np.pad(self.act_mean, (0, self.A - len(self.act_mean)), constant_values=0.0)
        std = np.pad(self.act_std, (0, self.A - len(self.act_std)), constant_values=1.0)
        return (a * (std + 1e-6) + mean)[:, : self.out_dim]

    def predict(self, images, prompt, state, noise=None, seed=None, steps=10, uaor=None):
        if noise is None:
            noise = SeededNormal(seed).normal(self.H * self.A).reshape(self.H, self.A)
        noise = torch.from_numpy(np.asarray(noise, dtype=np.float32)).to(self.device)
        pre = self.prefix(images, prompt, uaor)
        x = self.sample(pre, self.normalize_state(state), noise, steps)
        return dict(pre=pre, normalized=x, actions=self.unnormalize(x), noise=noise)
