#!/usr/bin/env python3
"""Write the small checkpoint fixtures the Rust `checkpoint` tests read.

Outputs under tests/fixtures/checkpoint/ (all small, seeded, reproducible):

* `flat_f32.pt`, `flat_bf16.pt`: `torch.save(model.state_dict())` of a tiny module wrapped the way
  OpenVLA-OFT saves its heads (DDP wrapper => every key starts with `module.`), fp32 and bf16.
* `views.pt`: a plain dict whose tensors share one storage: a storage offset, a transposed
  (non-contiguous) view, a tied duplicate; plus f16 and int64 tensors.
* `nested.pt`: CogACT's layout: `{"model": {"projector": sd, "llm_backbone": sd, "vision_backbone": sd
  (bf16), "action_model": sd, "ema_diffusion": sd}, "epoch": 3}` with a tied lm_head.
* `<stem>.expected.safetensors`: the same tensors, keys flattened with `.` exactly as in the pickle
  (no `module.` stripping), contiguous copies: the values the Rust reader must reproduce bit-exactly.
* `tokenizer.json` + `tokenizer.expected.json`: a tiny Llama-style BPE tokenizer (`<unk>`, `<s>`,
  `</s>`, `▁`; Metaspace; BOS template) and the ids it gives for a few prompts.

Run from the repository root:  python3 tools/reference/pt_fixtures.py
"""

import json
import os
from collections import OrderedDict

import torch
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures", "checkpoint")


def flatten(obj, prefix=""):
    out = OrderedDict()
    if isinstance(obj, dict):
        for k, v in obj.items():
            name = f"{prefix}.{k}" if prefix else str(k)
            out.update(flatten(v, name))
    elif isinstance(obj, torch.Tensor):
        out[prefix] = obj.detach().clone().contiguous()
    return out


def save_pair(obj, stem):
    path = os.path.join(OUT, stem + ".pt")
    torch.save(obj, path)
    save_file(dict(flatten(obj)), os.path.join(OUT, stem + ".expected.safetensors"))
    return path


class Head(torch.nn.Module):
    """A miniature OFT MLPResNet-like head: model.{layer_norm1, fc1, mlp_resnet_blocks.0.ffn.{0,1}, fc2}."""

    def __init__(self):
        super().__init__()
        self.layer_norm1 = torch.nn.LayerNorm(6)
        self.fc1 = torch.nn.Linear(6, 5)
        self.mlp_resnet_blocks = torch.nn.ModuleList(
            [torch.nn.Sequential(torch.nn.LayerNorm(5), torch.nn.Linear(5, 5), torch.nn.ReLU())]
        )
        self.fc2 = torch.nn.Linear(5, 3)


class Wrapped(torch.nn.Module):
    """What DDP does to names: `module.` + the wrapped module's names."""

    def __init__(self, inner):
        super().__init__()
        self.module = inner


class Outer(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.model = Head()
        # Rename to OFT's `ffn` attribute so the key reads `mlp_resnet_blocks.0.ffn.1.weight`.
        blocks = torch.nn.ModuleList()
        for seq in self.model.mlp_resnet_blocks:
            b = torch.nn.Module()
            b.ffn = seq
            blocks.append(b)
        self.model.mlp_resnet_blocks = blocks


def randomize(module):
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn_like(p))


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(0)

    head = Wrapped(Outer())
    randomize(head)
    save_pair(head.state_dict(), "flat_f32")
    save_pair(head.to(torch.bfloat16).state_dict(), "flat_bf16")

    base = torch.randn(4, 6)
    views = {
        "base": base,
        "offset": base[1:3],          # storage offset 6 elements
        "column": base[:, 2],         # strided view (stride 6)
        "transposed": base.t(),       # non-contiguous, Fortran order
        "tied": base,                 # the same tensor twice
        "half": torch.randn(3, 2).half(),
        "long": torch.arange(-3, 5, dtype=torch.int64).reshape(2, 4),
        "scalar": torch.tensor(2.5),
        "step": 7,                    # not a tensor: ignored by the reader
    }
    save_pair(views, "views")

    def sd(names_shapes, dtype=torch.float32):
        d = OrderedDict()
        for name, shape in names_shapes:
            d[name] = torch.randn(*shape).to(dtype)
        return d

    llm = sd(
        [
            ("llm.model.embed_tokens.weight", (10, 4)),
            ("llm.model.layers.0.self_attn.q_proj.weight", (4, 4)),
            ("llm.model.layers.0.input_layernorm.weight", (4,)),
            ("llm.model.norm.weight", (4,)),
        ]
    )
    llm["llm.lm_head.weight"] = llm["llm.model.embed_tokens.weight"]  # tied: shared storage
    projector = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.GELU(), torch.nn.Linear(8, 4))
    randomize(projector)
    nested = {
        "model": {
            "projector": projector.state_dict(),
            "llm_backbone": llm,
            "vision_backbone": sd(
                [
                    ("dino_featurizer.cls_token", (1, 1, 3)),
                    ("dino_featurizer.blocks.0.ls1.gamma", (3,)),
                    ("siglip_featurizer.pos_embed", (1, 2, 3)),
                ],
                torch.bfloat16,
            ),
            "action_model": sd(
                [("net.x_embedder.linear.weight", (5, 7)), ("net.z_embedder.uncondition", (1, 4))]
            ),
            "ema_diffusion": sd([("net.x_embedder.linear.weight", (5, 7))]),
        },
        "epoch": 3,
        "note": "ignored",
    }
    save_pair(nested, "nested")

    write_tokenizer()
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"wrote {len(os.listdir(OUT))} files, {total} bytes, to {os.path.normpath(OUT)}")


def write_tokenizer():
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

    tok = Tokenizer(models.BPE(unk_token="<unk>", fuse_unk=True, byte_fallback=False))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="never", split=False)
    tok.decoder = decoders.Sequence(
        [decoders.Replace("▁", " "), decoders.Fuse(), decoders.Strip(content=" ", left=1, right=0)]
    )
    corpus = [
        "In: What action should the robot take to pick up the black bowl?\nOut:",
        "In: What action should the robot take to open the top drawer?\nOut:",
        "put the bowl on the plate",
        "pick up the alphabet soup and place it in the basket",
    ] * 4
    trainer = trainers.BpeTrainer(
        vocab_size=64,
        special_tokens=["<unk>", "<s>", "</s>"],
        initial_alphabet=["▁"],
        show_progress=False,
    )
    tok.train_from_iterator(corpus, trainer=trainer)
    tok.post_processor = processors.TemplateProcessing(
        single="<s> $A", pair="<s> $A <s> $B", special_tokens=[("<s>", tok.token_to_id("<s>"))]
    )
    tok.save(os.path.join(OUT, "tokenizer.json"))
    prompts = ["In: What action should the robot take to pick up the black bowl?\nOut:", "put the bowl"]
    expected = {
        "special": {t: tok.token_to_id(t) for t in ["<unk>", "<s>", "</s>", "▁"]},
        "encodings": [{"text": p, "ids": tok.encode(p).ids} for p in prompts],
    }
    with open(os.path.join(OUT, "tokenizer.expected.json"), "w") as f:
        json.dump(expected, f, indent=1, ensure_ascii=False)


if __name__ == "__main__":
    main()
