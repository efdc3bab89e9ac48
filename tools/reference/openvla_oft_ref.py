"""PyTorch reference for OpenVLA-OFT inference (L1 head, N images + proprio, batch 1), with UaOR hooks.

Ground truth for the Rust `openvla_oft` policy parity tests (tests/fixtures/openvla-oft/). It follows
/work/shared/spec/models/openvla-oft.md; it is an independent reimplementation of the upstream
(moojink/openvla-oft) inference path, not a copy:

- vision: two timm ViTs (timm's own modules, built by `vision_fixtures.build`), Prismatic's read-out
  `get_intermediate_layers(n={depth - 2})` (`vision_fixtures.prismatic_readout`): the output of the
  second-to-last block, patch tokens only; per image [DINOv2 | SigLIP] channels, images along tokens;
- fused GELU projector fc1 -> GELU -> fc2 -> GELU -> fc3 (exact erf GELU);
- proprio: q01/q99 normalization + clip to [-1, 1] in float64 (as upstream's numpy), then fc1 -> GELU -> fc2;
- prompt `In: What action should the robot take to {instruction.lower()}?\\nOut:` with BOS, then the "▁"
  id appended unless already last, 56 placeholder ids (embeddings zeroed) and the `</s>` id;
- sequence BOS | vision (N*256) | proprio (1) | prompt after BOS | 56 zeros | </s>;
- LLM: transformers' Llama modules driven layer by layer by `uaor_ref.RefDecoder` with a FULLY
  BIDIRECTIONAL (all-zero) additive mask, so UaOR can hook in;
- read-out: final-norm hidden states at [L-58, L-2) -> [chunk, 7*d] -> MLPResNet -> normalized actions,
  un-normalized with the action q01/q99 and mask in float64 (upstream's numpy expression).

UaOR (uaor.md): Action Entropy over the 56 placeholders [L-57, L-1) (the author's set), observation
memory = the N*256+1 rows at indices 1 .. N*256+1 of the LLM input (patches + proprio).

Usage:
    ref = OpenVLAOFTRef("tests/fixtures/openvla-oft/tiny")
    out = ref.predict(images=[primary_u8_hwc, wrist_u8_hwc], proprio=state8, instruction="pick up ...",
                      uaor=UaorConfig(gamma=0.5, alpha=0.05))
    out["actions"]  # float64 [8, 7]
"""

from __future__ import annotations

import glob
import json
import os
import sys
from collections import OrderedDict

import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from uaor_ref import RefDecoder, UaorConfig, additive_mask, block_ids_for  # noqa: E402,F401
from vision_fixtures import (  # noqa: E402
    DINO_MEAN,
    DINO_STD,
    SIGLIP_MEAN,
    SIGLIP_STD,
    build as build_timm,
    normalize as normalize_u8,
    prismatic_readout,
)

PROMPT_TEMPLATE = "In: What action should the robot take to {}?\nOut:"

# LIBERO platform constants (spec §10): chunk 8, action dim 7, proprio dim 8, q01/q99 bounds.
NUM_ACTIONS_CHUNK = 8
ACTION_DIM = 7
PROPRIO_DIM = 8
NUM_ACTION_TOKENS = NUM_ACTIONS_CHUNK * ACTION_DIM  # 56
# Placeholder id for the 56 action slots. Upstream uses torch.ones (id 1); the embedding is zeroed anyway.
PLACEHOLDER_ID = 1
MLP_RESNET_BLOCKS = 2
HEAD_LN_EPS = 1e-5  # nn.LayerNorm default in the action head


# ----------------------------------------------------------------------------------------------------------------
# small modules (named like upstream, so the saved state dicts have the official keys)


class FusedProjector(nn.Module):
    """Prismatic fused projector: fc1 (vision_dim -> 4*vision_dim), GELU, fc2 (-> llm), GELU, fc3 (llm -> llm)."""

    def __init__(self, vision_dim: int, llm_dim: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or 4 * vision_dim
        self.fc1 = nn.Linear(vision_dim, hidden, bias=True)
        self.fc2 = nn.Linear(hidden, llm_dim, bias=True)
        self.fc3 = nn.Linear(llm_dim, llm_dim, bias=True)
        self.act_fn1 = nn.GELU()
        self.act_fn2 = nn.GELU()

    def forward(self, x):
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))


class ProprioProjector(nn.Module):
    """fc1 (proprio_dim -> llm), GELU, fc2 (llm -> llm)."""

    def __init__(self, llm_dim: int, proprio_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim, bias=True)
        self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)
        self.act_fn1 = nn.GELU()

    def forward(self, p):
        return self.fc2(self.act_fn1(self.fc1(p)))


class MLPResNetBlock(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """LayerNorm -> fc1 -> ReLU -> blocks (x + ReLU(Linear(LayerNorm x))) -> LayerNorm -> fc2."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for b in self.mlp_resnet_blocks:
            x = b(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """Keys `model.*` (saved under DDP as `module.model.*`)."""

    def __init__(self, input_dim: int, hidden_dim: int, action_dim: int = ACTION_DIM):
        super().__init__()
        self.model = MLPResNet(MLP_RESNET_BLOCKS, input_dim * action_dim, hidden_dim, action_dim)

    def predict_action(self, hidden_rows: torch.Tensor, chunk: int = NUM_ACTIONS_CHUNK) -> torch.Tensor:
        """hidden_rows [B, chunk*action_dim, d] -> [B, chunk, action_dim] (row-major reshape)."""
        B = hidden_rows.shape[0]
        return self.model(hidden_rows.reshape(B, chunk, -1))


class DDPWrapper(nn.Module):
    """What torch DistributedDataParallel does to the names: `module.` + the wrapped module's names."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.module = inner


# ----------------------------------------------------------------------------------------------------------------
# numerics shared with upstream's numpy code


def normalize_proprio(proprio, stats: dict) -> np.ndarray:
    """float64: clip(where(mask, 2(p - q01)/(q99 - q01 + 1e-8) - 1, p), -1, 1); no mask = all dims."""
    p = np.asarray(proprio, dtype=np.float64)
    low, high = np.array(stats["q01"]), np.array(stats["q99"])
    mask = stats.get("mask", np.ones_like(low, dtype=bool))
    return np.clip(np.where(mask, 2 * (p - low) / (high - low + 1e-8) - 1, p), a_min=-1.0, a_max=1.0)


def unnormalize_actions(normalized: np.ndarray, stats: dict) -> np.ndarray:
    """Upstream's expression, verbatim in numpy semantics: `normalized` is float32, so 0.5 * (x + 1) is
    computed in float32; the product with the float64 (q99 - q01 + 1e-8) and the + q01 are float64.
    Masked-out dims pass x through (as float64)."""
    x = np.asarray(normalized, dtype=np.float32)
    low, high = np.array(stats["q01"]), np.array(stats["q99"])
    mask = stats.get("mask", np.ones_like(low, dtype=bool))
    return np.where(mask, 0.5 * (x + 1) * (high - low + 1e-8) + low, x)


def pixel_values(images_u8, device=None) -> torch.Tensor:
    """uint8 HWC RGB images (already 224x224) -> [1, 6N, H, W] f32: per image [DINOv2 (3) | SigLIP (3)].
    `device` (None = the CPU): where the uint8 images are moved and normalized."""
    chans = []
    for img in images_u8:
        img = np.array(img, dtype=np.uint8, copy=True)  # writable, C-contiguous HWC
        chans += [normalize_u8(img, DINO_MEAN, DINO_STD, device), normalize_u8(img, SIGLIP_MEAN, SIGLIP_STD, device)]
    return torch.cat(chans, dim=0)[None].contiguous()


# ----------------------------------------------------------------------------------------------------------------
# checkpoint loading


def load_sharded_safetensors(ckpt_dir: str) -> "OrderedDict[str, torch.Tensor]":
    idx = os.path.join(ckpt_dir, "model.safetensors.index.json")
    out = OrderedDict()
    if os.path.exists(idx):
        with open(idx) as f:
            wm = json.load(f)["weight_map"]
        for shard in sorted(set(wm.values())):
            part = load_file(os.path.join(ckpt_dir, shard))
            for k, v in part.items():
                assert wm[k] == shard, (k, shard)
                out[k] = v
        assert set(out) == set(wm), set(wm) ^ set(out)
    else:
        out.update(load_file(os.path.join(ckpt_dir, "model.safetensors")))
    return out


def load_pt_state_dict(path: str) -> "OrderedDict[str, torch.Tensor]":
    """A DDP-saved head state dict (`module.` prefix stripped), as f32. `.pt` (torch zip-pickle, the official
    format) or `.safetensors` (what `vla-serve synth` writes), chosen by the file name's extension."""
    if path.endswith(".safetensors"):
        sd = load_file(path)
    else:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    out = OrderedDict()
    for k, v in sd.items():
        assert k.startswith("module."), k
        out[k[len("module."):]] = v.float()
    return out


def find_head_file(ckpt_dir: str, stem: str) -> str | None:
    """`{stem}--{S}_checkpoint.pt` or, failing that, `{stem}--{S}_checkpoint.safetensors`; None if neither."""
    pt = find_one(ckpt_dir, f"{stem}--*_checkpoint.pt")
    st = find_one(ckpt_dir, f"{stem}--*_checkpoint.safetensors")
    assert pt is None or st is None or os.path.splitext(pt)[0] == os.path.splitext(st)[0], (pt, st)
    return pt if pt is not None else st


def sub_state(sd: dict, prefix: str) -> "OrderedDict[str, torch.Tensor]":
    return OrderedDict((k[len(prefix):], v) for k, v in sd.items() if k.startswith(prefix))


def find_one(ckpt_dir: str, pattern: str) -> str | None:
    hits = sorted(glob.glob(os.path.join(ckpt_dir, pattern)))
    assert len(hits) <= 1, hits
    return hits[0] if hits else None


def load_module(make, state: dict, dtype: torch.dtype) -> nn.Module:
    """`make()` built on the meta device (no random init, as from_pretrained does), the tensors of `state`
    assigned (strict: every key, no extra), then cast to `dtype`, in eval mode. Non-persistent buffers (not in
    a state dict) stay on meta: the caller rebuilds them (checked by `assert_materialized`)."""
    with torch.device("meta"):
        m = make()
    m.load_state_dict(state, strict=True, assign=True)
    return m.to(dtype).eval()


def assert_materialized(m: nn.Module):
    meta = [n for n, t in [*m.named_parameters(), *m.named_buffers()] if t.is_meta]
    assert not meta, f"tensors left on the meta device: {meta}"


def token_id(tok, token: str) -> int:
    i = tok.convert_tokens_to_ids(token)
    assert i is not None and i != tok.unk_token_id or token == "<unk>", f"token {token!r} not in the tokenizer"
    return int(i)


class OpenVLAOFTRef:
    """The whole OpenVLA-OFT policy, loaded from an official-layout checkpoint directory."""

    def __init__(
        self,
        ckpt_dir: str,
        unnorm_key: str | None = None,
        num_images: int = 2,
        attn: str = "eager",
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ):
        """`dtype` is the compute dtype: the weights (whatever their stored dtype, e.g. bf16) are assigned to
        modules built without random init, then cast to `dtype`. Proprio normalization and un-normalization stay
        in float64 / numpy as upstream; the head's output is read back as f32.

        `device`: where the modules (after the cast) and every tensor of the forward live (the uint8 images are
        moved there, then normalized); results come back through `.cpu()`."""
        from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

        self.dir = ckpt_dir
        self.dtype = dtype
        self.device = torch.device(device)
        with open(os.path.join(ckpt_dir, "config.json")) as f:
            self.config = cfg = json.load(f)
        assert cfg["model_type"] == "openvla", cfg["model_type"]
        assert cfg["use_fused_vision_backbone"], "only the fused DINOv2 + SigLIP backbone is implemented"
        self.num_images = num_images

        # --- norm stats: dataset_statistics.json overrides config.norm_stats
        stats_path = os.path.join(ckpt_dir, "dataset_statistics.json")
        if os.path.exists(stats_path):
            with open(stats_path) as f:
                norm_stats = json.load(f)
        else:
            norm_stats = cfg["norm_stats"]
        if unnorm_key is None:
            assert len(norm_stats) == 1, f"several unnorm keys, pick one of {list(norm_stats)}"
            unnorm_key = next(iter(norm_stats))
        self.unnorm_key = unnorm_key
        self.action_stats = norm_stats[unnorm_key]["action"]
        self.proprio_stats = norm_stats[unnorm_key]["proprio"]

        sd = load_sharded_safetensors(ckpt_dir)

        # --- vision: timm's own modules; LayerScale `scale_factor` -> timm's `gamma`
        ids = cfg["timm_model_ids"]
        margs = cfg.get("timm_model_args")
        overrides = cfg.get("timm_override_act_layers", [None] * len(ids))
        self.vits = []
        for i, (mid, prefix) in enumerate(zip(ids, ["vision_backbone.featurizer.", "vision_backbone.fused_featurizer."])):
            args = dict(margs[i]) if margs else {"img_size": cfg["image_sizes"][i]}
            if overrides[i] is not None:
                args["act_layer"] = overrides[i]
            vsd = OrderedDict((k.replace(".scale_factor", ".gamma"), v) for k, v in sub_state(sd, prefix).items())
            vit = load_module(lambda: build_timm(mid, args), vsd, dtype)
            assert_materialized(vit)
            vit.to(self.device)
            for blk in vit.blocks:  # Prismatic: exact erf GELU (timm_override_act_layers null)
                act = blk.mlp.act
                assert isinstance(act, nn.GELU) and act.approximate == "none" or overrides[i] is not None, act
            self.vits.append(vit)
        self.readouts = [prismatic_readout(v) for v in self.vits]
        self.vision_dim = sum(v.embed_dim for v in self.vits)
        self.patches_per_image = self.vits[0].patch_embed.num_patches
        assert self.vits[1].patch_embed.num_patches == self.patches_per_image

        # --- LLM (transformers' Llama modules), driven layer by layer by RefDecoder
        tc = dict(cfg["text_config"])
        tc.pop("model_type", None)
        lcfg = LlamaConfig(**tc)
        lcfg._attn_implementation = attn
        self.llm = load_module(lambda: LlamaForCausalLM(lcfg), sub_state(sd, "language_model."), dtype)
        # RoPE inv_freq is a non-persistent buffer: rebuilt on the CPU in f32 (RefDecoder computes cos/sin in
        # f32 from it, then casts, as HF does)
        self.llm.model.rotary_emb = type(self.llm.model.rotary_emb)(config=lcfg)
        assert_materialized(self.llm)
        self.llm.to(self.device)  # before RefDecoder, which keeps the (moved) inv_freq buffer
        self.dec = RefDecoder(self.llm)
        assert self.dec.inv_freq.dtype == torch.float32
        self.d = lcfg.hidden_size

        # --- projector
        p = sub_state(sd, "projector.")
        self.projector = load_module(
            lambda: FusedProjector(self.vision_dim, self.d, hidden=p["fc1.weight"].shape[0]), p, dtype
        ).to(self.device)
        used = {k for k in sd if k.startswith(("vision_backbone.", "language_model.", "projector."))}
        assert used == set(sd), set(sd) - used

        # --- heads (.pt or .safetensors, DDP `module.` prefix)
        ah_path = find_head_file(ckpt_dir, "action_head")
        assert ah_path is not None, f"no action_head--*_checkpoint.{{pt,safetensors}} in {ckpt_dir}"
        ah = load_pt_state_dict(ah_path)
        ah_hidden = ah["model.fc1.weight"].shape[0]
        self.action_head = load_module(lambda: L1RegressionActionHead(self.d, ah_hidden), ah, dtype).to(self.device)
        pp_path = find_head_file(ckpt_dir, "proprio_projector")
        self.proprio_projector = None
        if pp_path is not None:
            pp = load_pt_state_dict(pp_path)
            self.proprio_projector = load_module(
                lambda: ProprioProjector(self.d, pp["fc1.weight"].shape[1]), pp, dtype
            ).to(self.device)

        # --- tokenizer: ids looked up, never hard-coded
        self.tokenizer = PreTrainedTokenizerFast(tokenizer_file=os.path.join(ckpt_dir, "tokenizer.json"))
        self.bos_id = token_id(self.tokenizer, "<s>")
        self.eos_id = token_id(self.tokenizer, "</s>")
        self.space_id = token_id(self.tokenizer, "\u2581")

    # ------------------------------------------------------------------------------------------------------------
    def prompt_ids(self, instruction: str) -> list[int]:
        """BOS + prompt tokens (+ "▁" unless already last). Its length is P."""
        text = PROMPT_TEMPLATE.format(instruction.lower())
        ids = list(self.tokenizer(text, add_special_tokens=True)["input_ids"])
        assert ids[0] == self.bos_id, ids
        if ids[-1] != self.space_id:
            ids.append(self.space_id)
        return ids

    def geometry(self, P: int) -> dict:
        n_obs = self.num_images * self.patches_per_image + (1 if self.proprio_projector is not None else 0)
        L = 1 + n_obs + (P - 1) + NUM_ACTION_TOKENS + 1
        return {
            "P": P,
            "L": L,
            "num_obs_tokens": n_obs,
            # head read-out (spec §8): [L-58, L-2) = [512+P, 568+P) for 2 images + proprio
            "head_positions": [L - NUM_ACTION_TOKENS - 2, L - 2],
            # UaOR Action Entropy (author's set): the 56 placeholders [L-57, L-1)
            "entropy_positions": [L - NUM_ACTION_TOKENS - 1, L - 1],
            "placeholder_positions": [L - NUM_ACTION_TOKENS - 1, L - 1],
            "memory_rows": [1, 1 + n_obs],
            "stop_position": L - 1,
        }

    @torch.no_grad()
    def vision_features(self, pix: torch.Tensor):
        """pix [1, 6N, H, W] -> fused [1, N*256, D_dino + D_siglip], plus per-image per-backbone features."""
        per = []
        fused = []
        for i in range(self.num_images):
            img = pix[:, 6 * i: 6 * i + 6]
            parts = [self.readouts[0](img[:, :3]), self.readouts[1](img[:, 3:])]
            per.append(parts)
            fused.append(torch.cat(parts, dim=2))
        return torch.cat(fused, dim=1), per

    @torch.no_grad()
    def build_inputs(self, images, proprio, instruction: str) -> dict:
        assert len(images) == self.num_images
        pix = pixel_values(images, None if self.device.type == "cpu" else self.device)  # f32
        feats, per = self.vision_features(pix.to(self.dtype))
        obs_tokens = self.projector(feats)  # [1, N*256, d]
        proprio_norm = None
        if self.proprio_projector is not None:
            proprio_norm = normalize_proprio(proprio, self.proprio_stats)
            pt = torch.tensor(proprio_norm, dtype=torch.float32).reshape(1, -1).to(self.device, self.dtype)
            obs_tokens = torch.cat([obs_tokens, self.proprio_projector(pt)[:, None, :]], dim=1)
        ids = self.prompt_ids(instruction)
        P = len(ids)
        seq_ids = ids + [PLACEHOLDER_ID] * NUM_ACTION_TOKENS + [self.eos_id]
        emb = self.llm.model.embed_tokens(torch.tensor([seq_ids], device=self.device))
        emb[:, P: P + NUM_ACTION_TOKENS] = 0.0  # placeholders: exact zeros
        x = torch.cat([emb[:, :1], obs_tokens, emb[:, 1:]], dim=1).contiguous()
        geo = self.geometry(P)
        assert x.shape[1] == geo["L"], (x.shape, geo)
        return {
            "pixel_values": pix,
            "vision_per_image": per,
            "fused_features": feats,
            "obs_tokens": obs_tokens[0],
            "proprio_normalized": proprio_norm,
            "prompt_ids": ids,
            "sequence_ids": seq_ids,
            "inputs_embeds": x,
            **geo,
        }

    @torch.no_grad()
    def predict(
        self,
        images,
        proprio,
        instruction: str,
        uaor: UaorConfig | None = None,
        causal: bool = False,
        lens_mode: str = "actions",
    ):
        """`lens_mode` (UaOR only): "actions" projects just the entropy rows through the LM head; "full" is the
        author's way (every position, then select the rows) -- the same entropies up to rounding, more work."""
        inp = self.build_inputs(images, proprio, instruction)
        x, L = inp["inputs_embeds"], inp["L"]
        kind = "causal" if causal else "bidirectional"  # causal only to show that it is wrong
        mask = additive_mask(block_ids_for(kind, 1, L, device=x.device), [L], dtype=x.dtype)
        e0, e1 = inp["entropy_positions"]
        m0, m1 = inp["memory_rows"]
        out = self.dec.forward(
            x,
            mask,
            [L],
            uaor=uaor,
            action_positions=[list(range(e0, e1))],
            memories=[x[0, m0:m1].clone()],
            lens_mode=lens_mode,
        )
        h0, h1 = inp["head_positions"]
        rows = out.final[:, h0:h1]
        norm_actions = self.action_head.predict_action(rows)[0]  # [8, 7] f32
        na = norm_actions.float().cpu().numpy()
        actions = unnormalize_actions(na, self.action_stats)
        return {
            **inp,
            "final": out.final[0],
            "normalized_actions": na,
            "actions": actions,
            "entropy": None if out.entropy is None else out.entropy[0].tolist(),
            "injected": None if out.injected is None else out.injected[0].tolist(),
        }
