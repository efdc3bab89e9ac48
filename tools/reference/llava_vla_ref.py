"""PyTorch reference for LLaVA-VLA (0.5B) inference with UaOR at every decoding step.

Follows /work/shared/spec/models/llava-vla.md: PIL composite (Lanczos per camera, bicubic to the
tower size), HF `SiglipVisionModel` with the last encoder layer deleted and no post-norm, the
`mlp2x_gelu` projector (erf GELU) + `image_newline`, the Qwen2 chat prompt with 15 proprio bin
ids, greedy decoding with a KV cache, the OpenVLA-style bin mapping, gripper to +-1.

The LM runs through its HF modules' weights but with an explicit cached layer loop, so the UaOR
hooks (entropy on the last position of each forward, next-layer FFN injection over that
forward's rows) are visible; the pieces are shared with `uaor_ref.py`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import yaml
import torch
from PIL import Image
from safetensors.torch import load_file
from tokenizers import Tokenizer
from transformers import Qwen2Config, Qwen2ForCausalLM, SiglipVisionConfig, SiglipVisionModel

from uaor_ref import UaorConfig, entropy_of_logits, inject_one, rotate_half

IMAGE_TOKEN_INDEX = -200
SYS = (
    "A chat between a curious human and an artificial intelligence robot. "
    "The robot provides actions to follow out the user's instructions."
)
NUM_ACTION_TOKENS = 35
HORIZON, ACTION_DIM = 5, 7
PROPRIO_DIM = 15
CAMERA_W, CAMERA_H = 334, 167


def composite(static: Image.Image, gripper: Image.Image) -> Image.Image:
    """Static on top, gripper below, each resized to 334x167 with PIL's Lanczos."""
    canvas = Image.new("RGB", (CAMERA_W, 2 * CAMERA_H))
    canvas.paste(static.resize((CAMERA_W, CAMERA_H), Image.LANCZOS), (0, 0))
    canvas.paste(gripper.resize((CAMERA_W, CAMERA_H), Image.LANCZOS), (0, CAMERA_H))
    return canvas


def pixel_values(canvas: Image.Image, size: int) -> torch.Tensor:
    """'square' image processing: bicubic to size x size, /255, (x - 0.5) / 0.5, [1, 3, H, W]."""
    arr = np.asarray(canvas.resize((size, size), Image.BICUBIC), dtype=np.float32) / 255.0
    arr = (arr - 0.5) / 0.5
    return torch.from_numpy(arr).permute(2, 0, 1)[None].contiguous()


# ---------------------------------------------------------------------------------------------
# action tokenizer


def bins():
    edges = np.linspace(-1, 1, 256)
    return edges, (edges[:-1] + edges[1:]) / 2.0


def encode_values(values: np.ndarray, vocab: int) -> list[int]:
    edges, _ = bins()
    v = np.clip(values, -1.0, 1.0)
    k = np.digitize(v, edges)  # index of the first edge > v, 1..256
    return [int(vocab - x) for x in k]


def decode_ids(ids: list[int], vocab: int) -> np.ndarray:
    _, centers = bins()
    idx = np.clip(vocab - np.asarray(ids) - 1, 0, len(centers) - 1)
    return centers[idx]


def proprio_ids(robot_obs: np.ndarray, mean: np.ndarray, std: np.ndarray, vocab: int) -> list[int]:
    z = ((robot_obs - mean) / (std + 1e-5)) / 3.0
    return encode_values(z, vocab)


# ---------------------------------------------------------------------------------------------
# model


def strip(sd: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}


@dataclass
class StepOut:
    token: int
    entropy: list[float] | None
    injected: list[bool] | None


class LlavaVlaRef:
    def __init__(self, ckpt: str, perturb: str | None = None):
        self.cfg = json.load(open(os.path.join(ckpt, "config.json")))
        assert self.cfg["image_aspect_ratio"] == "square", self.cfg["image_aspect_ratio"]
        assert self.cfg["mm_projector_type"] == "mlp2x_gelu"
        sd = {k: v.float() for k, v in load_file(os.path.join(ckpt, "model.safetensors")).items()}
        self.perturb = perturb
        self._vision(sd)
        self._lm(sd)
        self.tok = Tokenizer.from_file(os.path.join(ckpt, "tokenizer.json"))
        self.vocab = self.tok.get_vocab_size(with_added_tokens=False)
        stats = yaml.safe_load(open(os.path.join(ckpt, "statistics.yaml")))
        self.mean = np.asarray(stats["robot_obs"][0]["mean"], dtype=np.float64)
        self.std = np.asarray(stats["robot_obs"][0]["std"], dtype=np.float64)

    def _vision(self, sd):
        vc = SiglipVisionConfig(**self.cfg["mm_vision_tower_config"])
        tower = SiglipVisionModel(vc)
        # transformers 5 flattened `SiglipVisionModel.vision_model` away; the checkpoint keeps it.
        vm = getattr(tower, "vision_model", tower)
        vs = strip(sd, "model.vision_tower.vision_tower.vision_model.")
        missing, unexpected = vm.load_state_dict(vs, strict=False)
        # The checkpoint stores one layer fewer (deleted upstream) and no head.
        last = vc.num_hidden_layers - 1
        assert all(f"encoder.layers.{last}." in k or ".head." in k for k in missing), missing
        assert not unexpected, unexpected
        del vm.encoder.layers[-1:]
        self.tower, self.vm = tower.eval(), vm
        self.image_size = vc.image_size
        self.proj = torch.nn.Sequential(torch.nn.Linear(vc.hidden_size, self.cfg["hidden_size"]), torch.nn.GELU(),
                                        torch.nn.Linear(self.cfg["hidden_size"], self.cfg["hidden_size"]))
        self.proj.load_state_dict(strip(sd, "model.mm_projector."))
        self.newline = sd["model.image_newline"]

    def _lm(self, sd):
        fields = {k: v for k, v in self.cfg.items() if k not in ("model_type", "architectures")}
        qc = Qwen2Config(**fields)
        self.lm = Qwen2ForCausalLM(qc).eval()
        lm_sd = {k: v for k, v in sd.items() if k.startswith("model.") and not k.startswith(("model.vision_tower.", "model.mm_projector.", "model.image_newline"))}
        missing, unexpected = self.lm.load_state_dict(lm_sd, strict=False)
        assert set(missing) <= {"lm_head.weight"}, missing
        assert not unexpected, unexpected
        if qc.tie_word_embeddings:
            self.lm.lm_head.weight = self.lm.model.embed_tokens.weight
        self.L = qc.num_hidden_layers
        self.n_heads, self.n_kv = qc.num_attention_heads, qc.num_key_value_heads
        self.head_dim = qc.hidden_size // qc.num_attention_heads
        self.theta = qc.rope_parameters["rope_theta"] if getattr(qc, "rope_parameters", None) else qc.rope_theta
        self.inv_freq = 1.0 / (self.theta ** (torch.arange(0, self.head_dim, 2, dtype=torch.int64).float() / self.head_dim))

    # -- observation -> embeddings ------------------------------------------------------------

    @torch.no_grad()
    def visual_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        out = self.tower(pixel_values=pixels, output_hidden_states=True)
        feats = out.hidden_states[-1][0]  # output of the last kept layer, before post_layernorm
        if self.perturb == "post_layernorm":
            feats = self.vm.post_layernorm(feats)
        tokens = self.proj(feats)
        if self.cfg["mm_patch_merge_type"] == "spatial_unpad":
            tokens = torch.cat([tokens, self.newline[None]], 0)
        return tokens

    def prompt_ids(self, instruction: str, proprio: list[int]) -> list[int]:
        head = f"<|im_start|>system\n{SYS}<|im_end|>\n<|im_start|>user\n"
        mid = f"\n{instruction}\n"
        tail = "<|im_end|>\n<|im_start|>assistant\n"
        enc = lambda s: self.tok.encode(s, add_special_tokens=False).ids  # noqa: E731
        return enc(head) + [IMAGE_TOKEN_INDEX] + enc(mid) + proprio + enc(tail)

    # -- the cached LM ------------------------------------------------------------------------

    def _rope(self, start: int, n: int):
        pos = torch.arange(start, start + n, dtype=torch.float32)
        freqs = pos[:, None] * self.inv_freq[None, :]
        emb = torch.cat((freqs, freqs), -1)
        return emb.cos(), emb.sin()

    def _attend(self, attn, x, cache, l, start):
        S = x.shape[1]
        hd = self.head_dim
        q = attn.q_proj(x).view(1, S, self.n_heads, hd).transpose(1, 2)
        k = attn.k_proj(x).view(1, S, self.n_kv, hd).transpose(1, 2)
        v = attn.v_proj(x).view(1, S, self.n_kv, hd).transpose(1, 2)
        cos, sin = self._rope(start, S)
        q = q * cos + rotate_half(q) * sin
        k = k * cos + rotate_half(k) * sin
        if l in cache:
            k = torch.cat([cache[l][0], k], 2)
            v = torch.cat([cache[l][1], v], 2)
        cache[l] = (k, v)
        rep = self.n_heads // self.n_kv
        k, v = k.repeat_interleave(rep, 1), v.repeat_interleave(rep, 1)
        T = k.shape[2]
        scores = q @ k.transpose(2, 3) * hd**-0.5
        # Causal over the whole sequence: query i (absolute start + i) sees keys 0..start + i.
        allowed = torch.arange(T)[None, :] <= (start + torch.arange(S))[:, None]
        scores = scores.masked_fill(~allowed, torch.finfo(scores.dtype).min)
        p = torch.softmax(scores, -1, dtype=torch.float32)
        return attn.o_proj((p @ v).transpose(1, 2).reshape(1, S, -1))

    @torch.no_grad()
    def forward(self, embeds, cache, start, uaor: UaorConfig | None, memory):
        """One forward over `embeds` [1, S, d]; returns last-position logits and the trace."""
        m = self.lm.model
        h = embeds
        marks = [False] * self.L
        ent = []
        for l, layer in enumerate(m.layers):
            h = h + self._attend(layer.self_attn, layer.input_layernorm(h), cache, l, start)
            xf = layer.post_attention_layernorm(h)
            f = layer.mlp(xf)
            if uaor is not None and marks[l]:
                f = inject_one(xf[0], f[0], memory, xf.shape[1], uaor)[None]
            h = h + f
            if uaor is not None:
                u = float(entropy_of_logits(self.lm.lm_head(m.norm(h[0, -1:])), uaor.top_k).mean())
                ent.append(u)
                w0, w1 = uaor.window if uaor.window is not None else (0, self.L - 2)
                fire = w0 <= l <= w1 and l + 1 < self.L
                if uaor.trigger == "entropy":
                    fire = fire and u > uaor.gamma
                elif uaor.trigger == "none":
                    fire = False
                if fire:
                    marks[l + 1] = True
        logits = self.lm.lm_head(m.norm(h[0, -1]))
        return logits, (ent if uaor is not None else None), (marks if uaor is not None else None)

    @torch.no_grad()
    def predict(self, static: Image.Image, gripper: Image.Image, robot_obs, instruction: str,
                uaor: UaorConfig | None = None, include_newline: bool = True):
        pixels = pixel_values(composite(static, gripper), self.image_size)
        vis = self.visual_tokens(pixels)
        pids = proprio_ids(np.asarray(robot_obs, dtype=np.float64), self.mean, self.std, self.vocab)
        ids = self.prompt_ids(instruction, pids)
        embed = self.lm.model.embed_tokens
        at = ids.index(IMAGE_TOKEN_INDEX)
        parts = [embed(torch.tensor(ids[:at])), vis, embed(torch.tensor(ids[at + 1:]))]
        embeds = torch.cat(parts, 0)[None]
        vis_mem = vis if include_newline else vis[:-1]
        memory = torch.cat([vis_mem, embed(torch.tensor(pids))], 0)
        cache, start, steps, tokens = {}, 0, [], []
        x = embeds
        for _ in range(NUM_ACTION_TOKENS):
            logits, ent, inj = self.forward(x, cache, start, uaor, memory)
            start += x.shape[1]
            tok = int(torch.argmax(logits))
            tokens.append(tok)
            steps.append(StepOut(tok, ent, inj))
            x = embed(torch.tensor([tok]))[None]
        values = decode_ids(tokens, self.vocab).reshape(HORIZON, ACTION_DIM)
        values[:, -1] = np.where(values[:, -1] > 0, 1.0, -1.0)
        return {"prompt_ids": ids, "proprio_ids": pids, "tokens": tokens, "actions": values.tolist(),
                "steps": steps, "seq_len": embeds.shape[1], "pixels": pixels, "visual": vis}
