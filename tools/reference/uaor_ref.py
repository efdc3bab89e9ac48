"""Layer-by-layer PyTorch reference forward for HF Llama / Qwen2 / Gemma decoders, with UaOR hooks.

This is the ground truth the Rust `generic decoder` parity tests are checked against
(see /work/shared/spec/uaor.md and tools/reference/README.md for the pinned choices).

It reuses the HF modules' weights and their norm / MLP modules, but implements attention itself
(eager: q/k/v projection, rotate-half RoPE with HF's inv_freq, GQA/MQA repeat, scores * head_dim^-0.5,
additive mask, softmax in f32, o_proj), so every UaOR hook point is explicit.

Nothing here depends on the fixtures; `bench_decoder_torch.py` reuses it at a larger size.

Device: everything follows the model's device (`model.to(device)` before `RefDecoder(model)`, since it keeps the
RoPE `inv_freq` buffer) and the inputs' device (`block_ids_for(..., device=...)` for the masks). On the CPU
(the fixtures' case) the tensors and the order of the operations are the same as without these arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F


# ----------------------------------------------------------------------------------------------------------------
# masks


def allowed_matrix(block_ids: torch.Tensor, valid_len: list[int]) -> torch.Tensor:
    """bool [B, S, S]: query i may attend key j iff block[j] <= block[i] and j < valid_len[b]."""
    B, S = block_ids.shape
    q = block_ids[:, :, None]
    k = block_ids[:, None, :]
    allowed = k <= q
    dev = block_ids.device
    key_valid = torch.arange(S, device=dev)[None, :] < torch.tensor(valid_len, device=dev)[:, None]  # [B, S]
    return allowed & key_valid[:, None, :]


def additive_mask(block_ids: torch.Tensor, valid_len: list[int], dtype=torch.float32) -> torch.Tensor:
    """[B, 1, S, S] additive mask: 0 where allowed, finfo(dtype).min elsewhere (HF's convention)."""
    allowed = allowed_matrix(block_ids, valid_len)
    m = torch.zeros(allowed.shape, dtype=dtype, device=allowed.device)
    m.masked_fill_(~allowed, torch.finfo(dtype).min)
    return m[:, None, :, :]


def block_ids_for(kind: str, B: int, S: int, blocks: list[int] | None = None, device=None) -> torch.Tensor:
    """`device` None = the CPU (the fixtures); the masks built from these ids follow their device."""
    if kind == "causal":
        return torch.arange(S, device=device).repeat(B, 1)
    if kind == "bidirectional":
        return torch.zeros(B, S, dtype=torch.long, device=device)
    if kind == "block":
        assert blocks is not None and len(blocks) == S
        return torch.tensor(blocks, dtype=torch.long, device=device).repeat(B, 1)
    raise ValueError(kind)


# ----------------------------------------------------------------------------------------------------------------
# UaOR configuration


@dataclass
class UaorConfig:
    gamma: float = 0.8
    alpha: float = 0.05
    top_k: int = 256
    trigger: str = "entropy"  # entropy | all | none
    extractor: str = "retrieval"  # retrieval | mean_pool
    phi: str = "identity"  # identity | silu
    rescale: bool = True
    location: str = "next_ffn"  # next_ffn | next_attn | current_ffn
    window: list[int] | None = None  # [start, end] inclusive; None = [0, L-2]
    latch: bool = False

    def to_json(self) -> dict:
        return {
            "gamma": self.gamma,
            "alpha": self.alpha,
            "top_k": self.top_k,
            "trigger": self.trigger,
            "extractor": self.extractor,
            "phi": self.phi,
            "rescale": self.rescale,
            "location": self.location,
            "window": self.window,
            "latch": self.latch,
        }


@dataclass
class ForwardOut:
    final: torch.Tensor  # [B, S, d] after the final norm
    hidden: list[torch.Tensor] = field(default_factory=list)  # residual after each layer (pre final norm)
    entropy: torch.Tensor | None = None  # [B, L] f32
    injected: torch.Tensor | None = None  # [B, L] bool
    logits: torch.Tensor | None = None  # [B, S, V] (only when asked)


# ----------------------------------------------------------------------------------------------------------------
# pieces


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    h = x.shape[-1] // 2
    return torch.cat((-x[..., h:], x[..., :h]), dim=-1)


def rope_cos_sin(inv_freq: torch.Tensor, S: int, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin [S, head_dim], computed in f32 then cast (as HF does). Positions 0..S-1."""
    pos = torch.arange(S, dtype=torch.float32, device=inv_freq.device)
    freqs = pos[:, None] * inv_freq.float()[None, :]
    emb = torch.cat((freqs, freqs), dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def attention(attn, x: torch.Tensor, cos, sin, mask_add: torch.Tensor, n_heads: int, n_kv: int, head_dim: int):
    """Eager self-attention over the HF attention module's projections. Returns o_proj output [B, S, d]."""
    B, S, _ = x.shape
    q = attn.q_proj(x).view(B, S, n_heads, head_dim).transpose(1, 2)
    k = attn.k_proj(x).view(B, S, n_kv, head_dim).transpose(1, 2)
    v = attn.v_proj(x).view(B, S, n_kv, head_dim).transpose(1, 2)
    q = q * cos + rotate_half(q) * sin
    k = k * cos + rotate_half(k) * sin
    rep = n_heads // n_kv
    if rep > 1:  # head h uses kv head h // rep (HF repeat_kv)
        k = k.repeat_interleave(rep, dim=1)
        v = v.repeat_interleave(rep, dim=1)
    scores = torch.matmul(q, k.transpose(2, 3)) * (head_dim**-0.5)
    scores = scores + mask_add.to(scores.dtype)
    p = torch.softmax(scores, dim=-1, dtype=torch.float32).to(q.dtype)
    o = torch.matmul(p, v).transpose(1, 2).reshape(B, S, n_heads * head_dim)
    return attn.o_proj(o)


def entropy_of_logits(z: torch.Tensor, top_k: int) -> torch.Tensor:
    """z [..., V] -> normalized top-K entropy [...] in f32. K = min(top_k, V)."""
    z = z.float()
    K = min(top_k, z.shape[-1])
    v = torch.topk(z, K, dim=-1).values
    p = torch.softmax(v, dim=-1)
    plogp = torch.where(p > 0, p * torch.log(torch.where(p > 0, p, torch.ones_like(p))), torch.zeros_like(p))
    return -plogp.sum(-1) / math.log(K)


def inject_one(x: torch.Tensor, f: torch.Tensor, O: torch.Tensor, n_real: int, cfg: UaorConfig) -> torch.Tensor:
    """One sample: x [S, d] (block input after its norm), f [S, d] (block output), O [N_o, d]."""
    if cfg.extractor == "retrieval":
        s = x @ O.transpose(0, 1)  # [S, N_o], no scale, no softmax
        if cfg.phi == "silu":
            s = F.silu(s)
        elif cfg.phi != "identity":
            raise ValueError(cfg.phi)
        g = s @ O
    elif cfg.extractor == "mean_pool":
        g = O.mean(dim=0, keepdim=True).expand_as(f)
    else:
        raise ValueError(cfg.extractor)
    if cfg.rescale:
        c = f[:n_real].abs().mean() / (g[:n_real].abs().mean() + 1e-6)
    else:
        c = 1.0
    return (1.0 - cfg.alpha) * f + cfg.alpha * c * g


def inject_batch(x, f, mems, valid_len, which: list[bool], cfg: UaorConfig) -> torch.Tensor:
    if not any(which):
        return f
    out = f.clone()
    for b, on in enumerate(which):
        if on:
            out[b] = inject_one(x[b], f[b], mems[b], valid_len[b], cfg)
    return out


# ----------------------------------------------------------------------------------------------------------------
# the model wrapper


class RefDecoder:
    def __init__(self, model):
        self.model = model
        cfg = model.config
        self.L = cfg.num_hidden_layers
        self.n_heads = cfg.num_attention_heads
        self.n_kv = cfg.num_key_value_heads
        self.head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads
        self.inv_freq = model.model.rotary_emb.inv_freq
        assert getattr(model.model.rotary_emb, "attention_scaling", 1.0) == 1.0
        for layer in model.model.layers:
            assert abs(layer.self_attn.scaling - self.head_dim**-0.5) < 1e-12

    def lens(self, rows: torch.Tensor) -> torch.Tensor:
        return self.model.lm_head(self.model.model.norm(rows))

    def action_entropy(self, h, action_positions, top_k, lens_mode="actions") -> torch.Tensor:
        """[B] mean normalized top-K entropy over each sample's action positions."""
        out = []
        if lens_mode == "full":  # author's way: project every position, then select
            z_all = self.lens(h)
        for b, pos in enumerate(action_positions):
            idx = torch.as_tensor(pos, dtype=torch.long, device=h.device)
            z = z_all[b, idx] if lens_mode == "full" else self.lens(h[b, idx])
            out.append(entropy_of_logits(z, top_k).mean())
        return torch.stack(out)

    @torch.no_grad()
    def forward(
        self,
        inputs_embeds: torch.Tensor,  # [B, S, d], the decoder input (after any embedding scale)
        mask_add: torch.Tensor,  # [B, 1, S, S] additive
        valid_len: list[int],
        uaor: UaorConfig | None = None,
        action_positions: list[list[int]] | None = None,
        memories: list[torch.Tensor] | None = None,  # per sample [N_o, d]
        keep_hidden: bool = False,
        want_logits: bool = False,
        lens_mode: str = "actions",
    ) -> ForwardOut:
        m = self.model
        B, S, _ = inputs_embeds.shape
        L = self.L
        cos, sin = rope_cos_sin(self.inv_freq, S, inputs_embeds.dtype)
        h = inputs_embeds
        hidden = []
        entropy = torch.zeros(B, L, dtype=torch.float32, device=inputs_embeds.device) if uaor is not None else None
        marks = [[False] * L for _ in range(B)]
        latched = [False] * B
        if uaor is not None:
            w0, w1 = uaor.window if uaor.window is not None else (0, L - 2)
            assert uaor.location in ("next_ffn", "next_attn", "current_ffn"), uaor.location
            assert uaor.trigger in ("entropy", "all", "none"), uaor.trigger

        for l, layer in enumerate(m.model.layers):
            inj_attn = [uaor is not None and uaor.location == "next_attn" and marks[b][l] for b in range(B)]
            inj_ffn = [uaor is not None and uaor.location == "next_ffn" and marks[b][l] for b in range(B)]

            xa = layer.input_layernorm(h)
            a = attention(layer.self_attn, xa, cos, sin, mask_add, self.n_heads, self.n_kv, self.head_dim)
            a = inject_batch(xa, a, memories, valid_len, inj_attn, uaor)
            h_mid = h + a
            xf = layer.post_attention_layernorm(h_mid)
            f = layer.mlp(xf)
            f_inj = inject_batch(xf, f, memories, valid_len, inj_ffn, uaor)
            h = h_mid + f_inj

            if uaor is not None:
                u = self.action_entropy(h, action_positions, uaor.top_k, lens_mode)
                entropy[:, l] = u
                fire = []
                for b in range(B):
                    ok = w0 <= l <= w1 and not latched[b]
                    if uaor.location != "current_ffn":
                        ok = ok and l + 1 < L
                    if uaor.trigger == "entropy":
                        ok = ok and bool(u[b] > uaor.gamma)
                    elif uaor.trigger == "none":
                        ok = False
                    fire.append(ok)
                    if ok and uaor.latch:
                        latched[b] = True
                for b in range(B):
                    if fire[b]:
                        if uaor.location == "current_ffn":
                            marks[b][l] = True
                        else:
                            marks[b][l + 1] = True
                if uaor.location == "current_ffn" and any(fire):
                    h = h_mid + inject_batch(xf, f, memories, valid_len, fire, uaor)
            if keep_hidden:
                hidden.append(h.clone())

        final = m.model.norm(h)
        out = ForwardOut(final=final, hidden=hidden)
        if uaor is not None:
            out.entropy = entropy
            out.injected = torch.tensor(marks, dtype=torch.bool)  # bookkeeping: on the CPU whatever the device
        if want_logits:
            out.logits = m.lm_head(final)
        return out
