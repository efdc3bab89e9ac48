#!/usr/bin/env python3
"""Parity fixture for the Rust vision backbone (crates/vla-models/src/vision.rs).

Builds two TINY timm ViTs with the structure of OpenVLA-OFT's fused Prismatic backbone
(DINOv2 ViT-L/14 reg4 and SigLIP So400M/14: same registered model ids, only sizes overridden),
fills them with seeded random weights, and writes into tests/fixtures/vision/:

- model.safetensors: both state dicts under the Prismatic prefixes
  (`vision_backbone.featurizer.`, `vision_backbone.fused_featurizer.`; timm's LayerScale `gamma`
  renamed to `scale_factor` as Prismatic does), including tensors the Rust side must NOT need
  (`norm.*`, `attn_pool.*`, the last block);
- config.json: `timm_model_ids`, `image_sizes`, `use_fused_vision_backbone`, `timm_model_args`
  (shared/spec/checkpoint-extensions.md);
- embed_class.safetensors / embed_class.json: a third tiny ViT with pos_embed covering the prefix
  tokens (timm keys, `gamma` kept), for the no_embed_class=False branch;
- io.safetensors: inputs and timm's own outputs (Prismatic's read-out
  `partial(get_intermediate_layers, n={len(blocks) - 2})`, plus block 0 and the last block).

Usage: python3 tools/reference/vision_fixtures.py [--out tests/fixtures/vision]
Requires torch, timm (tested with timm 1.0.31), safetensors, numpy.
"""
import argparse
import json
import os
from functools import partial

import numpy as np
import timm
import torch
from safetensors.torch import save_file

IDS = ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"]
IMG = 28
BATCH = 2
N_IMAGES = 2

# Official structure (init_values, reg_tokens, class_token, no_embed_class, global_pool) with tiny sizes.
# SigLIP keeps the official mlp_ratio so the int(embed_dim * mlp_ratio) truncation is exercised (-> 119).
ARGS = [
    dict(img_size=IMG, patch_size=7, embed_dim=24, depth=3, num_heads=2, mlp_ratio=4.0,
         init_values=1e-5, reg_tokens=4, class_token=True, no_embed_class=True,
         global_pool="token", qkv_bias=True),
    dict(img_size=IMG, patch_size=7, embed_dim=32, depth=3, num_heads=4, mlp_ratio=3.7362,
         init_values=None, reg_tokens=0, class_token=False, no_embed_class=False,
         global_pool="map", qkv_bias=True),
]
PREFIXES = ["vision_backbone.featurizer.", "vision_backbone.fused_featurizer."]

# Extra ViT for timm's other pos_embed branch (no_embed_class=False: pos_embed covers cls + registers),
# saved with timm's own LayerScale name `gamma` (CogACT's layout) and no prefix.
EMBED_CLASS_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
EMBED_CLASS_ARGS = dict(img_size=IMG, patch_size=7, embed_dim=16, depth=2, num_heads=2, mlp_ratio=2.0,
                        init_values=1e-5, reg_tokens=2, class_token=True, no_embed_class=False,
                        global_pool="token", qkv_bias=True)

# Prismatic's normalization constants (ImageNet rounded through bf16; SigLIP 0.5/0.5).
DINO_MEAN, DINO_STD = (0.484375, 0.455078125, 0.40625), (0.228515625, 0.2236328125, 0.224609375)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


def build(model_id, args):
    # As Prismatic builds its featurizers: num_classes=0 (no head), explicit img_size.
    return timm.create_model(model_id.split(".")[0], pretrained=False, num_classes=0, **args)


@torch.no_grad()
def randomize(model, gen):
    """Seeded weights far from timm's init so every tensor matters (LayerScale 1e-5 would hide blocks)."""
    for name, p in model.named_parameters():
        if name.endswith(".gamma"):  # LayerScale: O(1), mixed sign
            p.copy_(torch.empty(p.shape).uniform_(0.3, 1.0, generator=gen)
                    * torch.where(torch.rand(p.shape, generator=gen) < 0.2, -1.0, 1.0))
        elif "norm" in name and name.endswith(".weight"):
            p.copy_(1.0 + 0.3 * torch.randn(p.shape, generator=gen))
        elif name.endswith(".bias"):
            p.copy_(0.1 * torch.randn(p.shape, generator=gen))
        elif p.dim() >= 2 and "weight" in name:
            fan_in = int(np.prod(p.shape[1:]))
            p.copy_(1.3 * torch.randn(p.shape, generator=gen) / fan_in ** 0.5)
        else:  # cls_token, reg_token, pos_embed, attn_pool.latent
            p.copy_(0.5 * torch.randn(p.shape, generator=gen))


def prismatic_readout(model):
    # Prismatic: featurizer.forward = unpack_tuple(partial(get_intermediate_layers, n={len(blocks) - 2}))
    fwd = partial(model.get_intermediate_layers, n={len(model.blocks) - 2})
    return lambda x: fwd(x)[0]


def normalize(rgb8, mean, std, device=None):
    # torchvision ToTensor + Normalize in f32: /255, then (x - mean) / std per channel.
    # `device` (None = the CPU): the uint8 image is moved there first and normalized there.
    x = torch.from_numpy(rgb8)
    if device is not None:
        x = x.to(device)
    x = x.permute(2, 0, 1).float().div(255)
    return (x - torch.tensor(mean, device=x.device)[:, None, None]) / torch.tensor(std, device=x.device)[:, None, None]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "../../tests/fixtures/vision"))
    out = os.path.abspath(ap.parse_args().out)
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1234)

    models = [build(i, a).eval() for i, a in zip(IDS, ARGS)]
    ckpt = {}
    for model, prefix in zip(models, PREFIXES):
        randomize(model, gen)
        for k, v in model.state_dict().items():
            ckpt[prefix + k.replace(".gamma", ".scale_factor")] = v.contiguous().clone()

    # Already-normalized input: per image [DINOv2 (3) | SigLIP (3)], images along channels.
    pixels = torch.randn(BATCH, 6 * N_IMAGES, IMG, IMG, generator=gen)
    io = {"input.pixels": pixels}
    with torch.no_grad():
        fused = []
        for i in range(N_IMAGES):
            img = pixels[:, 6 * i: 6 * i + 6]
            parts = [prismatic_readout(m)(x) for m, x in zip(models, (img[:, :3], img[:, 3:]))]
            fused.append(torch.cat(parts, dim=2))
        io["expected.fused"] = torch.cat(fused, dim=1)
        # Per backbone on image 0: first, penultimate (= read-out) and last block, prefix dropped.
        for model, prefix, x in zip(models, PREFIXES, (pixels[:, 0:3], pixels[:, 3:6])):
            depth = len(model.blocks)
            name = prefix.split(".")[1]
            for k in (0, depth - 2, depth - 1):
                io[f"expected.{name}.block{k}"] = model.get_intermediate_layers(x, n=[k])[0]
            assert torch.equal(io[f"expected.{name}.block{depth - 2}"], prismatic_readout(model)(x))

        extra = build(EMBED_CLASS_ID, EMBED_CLASS_ARGS).eval()
        randomize(extra, gen)
        assert extra.pos_embed.shape[1] == (IMG // 7) ** 2 + 3
        for k in range(EMBED_CLASS_ARGS["depth"]):
            io[f"expected.embed_class.block{k}"] = extra.get_intermediate_layers(pixels[:, 0:3], n=[k])[0]

    # Pixel normalization: two uint8 HWC RGB images -> [1, 12, H, W].
    rgb8 = np.random.default_rng(7).integers(0, 256, size=(N_IMAGES, IMG, IMG, 3), dtype=np.uint8)
    chans = []
    for img in rgb8:
        chans += [normalize(img, DINO_MEAN, DINO_STD), normalize(img, SIGLIP_MEAN, SIGLIP_STD)]
    io["input.rgb8"] = torch.from_numpy(rgb8)
    io["expected.pixels_from_rgb8"] = torch.cat(chans, dim=0)[None]

    save_file(ckpt, os.path.join(out, "model.safetensors"))
    save_file({k: v.contiguous().clone() for k, v in extra.state_dict().items()},
              os.path.join(out, "embed_class.safetensors"))
    with open(os.path.join(out, "embed_class.json"), "w") as f:
        json.dump({"timm_model_id": EMBED_CLASS_ID, "timm_model_args": EMBED_CLASS_ARGS}, f, indent=2)
        f.write("\n")
    save_file({k: v.contiguous() for k, v in io.items()}, os.path.join(out, "io.safetensors"))
    config = {
        "model_type": "openvla",
        "timm_model_ids": IDS,
        "image_sizes": [IMG, IMG],
        "use_fused_vision_backbone": True,
        "timm_model_args": ARGS,
        "_generated_by": "tools/reference/vision_fixtures.py (timm %s, torch %s)" % (
            timm.__version__, torch.__version__),
    }
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
        f.write("\n")
    for k, v in io.items():
        print(f"{k:45s} {tuple(v.shape)} max|x|={v.float().abs().max().item():.4g}")


if __name__ == "__main__":
    main()
