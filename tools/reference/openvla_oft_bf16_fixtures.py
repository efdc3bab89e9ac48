#!/usr/bin/env python3
"""bf16 fixture for OpenVLA-OFT (issue 21, item 9): PyTorch runs the committed tiny official-layout checkpoint
(`tests/fixtures/openvla-oft/tiny`, written by `openvla_oft_fixtures.py`) in bf16 and in f32 on the same
observations, with UaOR's entropy trigger at a gamma chosen per observation so that every layer's entropy, in
both dtypes, is more than MARGIN away from it (so a decision cannot flip on rounding) and some layers trigger.

    python3 tools/reference/openvla_oft_bf16_fixtures.py            # writes tests/fixtures/openvla-oft/bf16.json

The tolerance the Rust test applies is measured here: how far bf16 rounding alone moves PyTorch's own answer
from its f32 answer (`drift`, max relative error of the actions over the whole chunk, as the parity tests
measure it).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from openvla_oft_ref import OpenVLAOFTRef  # noqa: E402
from uaor_ref import UaorConfig  # noqa: E402
from openvla_oft_fixtures import OBS  # noqa: E402

ROOT = os.path.join(HERE, "..", "..", "tests", "fixtures", "openvla-oft")
MARGIN = 1e-2
ALPHA = 0.3


def rel_err(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def pick_gamma(entropies: list[float]) -> float:
    """The midpoint of the widest gap between sorted entropies, among the gaps that leave at least one layer
    above (so something triggers); it must be more than MARGIN from every entropy."""
    e = sorted(entropies)
    gaps = [(e[i + 1] - e[i], (e[i] + e[i + 1]) / 2) for i in range(len(e) - 1)]
    width, gamma = max(gaps)
    assert width / 2 > MARGIN, f"no gamma {MARGIN} away from every entropy in {e}"
    return round(gamma, 4)


@torch.no_grad()
def main():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    ck = os.path.join(ROOT, "tiny")
    refs = {name: OpenVLAOFTRef(ck, dtype=dt) for name, dt in (("f32", torch.float32), ("bf16", torch.bfloat16))}
    probe = UaorConfig(gamma=2.0, alpha=ALPHA, trigger="entropy")  # gamma above every entropy: a trace, no injection
    docs = []
    for i, ob in enumerate(OBS):
        imgs = [np.asarray(Image.open(os.path.join(ROOT, f"obs{i}_{v}.png")).convert("RGB")) for v in ("primary", "wrist")]
        seen = []
        for ref in refs.values():
            seen += list(ref.predict(imgs, ob["proprio"], ob["instruction"], uaor=probe)["entropy"])
        gamma = pick_gamma(seen)
        cfg = UaorConfig(gamma=gamma, alpha=ALPHA, trigger="entropy")
        out = {name: ref.predict(imgs, ob["proprio"], ob["instruction"], uaor=cfg) for name, ref in refs.items()}
        for name, r in out.items():
            far = min(abs(x - gamma) for x in r["entropy"])
            assert far > MARGIN, f"obs{i} {name}: an entropy {far} from gamma {gamma}"
        assert out["f32"]["injected"] == out["bf16"]["injected"], "bf16 rounding flipped a decision in PyTorch itself"
        assert any(out["bf16"]["injected"]), f"obs{i}: nothing triggers at gamma {gamma}"
        drift = rel_err(out["bf16"]["actions"], out["f32"]["actions"])
        docs.append({
            "images": [f"obs{i}_primary.png", f"obs{i}_wrist.png"],
            "proprio": ob["proprio"],
            "instruction": ob["instruction"],
            "uaor": cfg.to_json(),
            "bf16": {"actions": np.asarray(out["bf16"]["actions"]).tolist(), "entropy": [float(x) for x in out["bf16"]["entropy"]],
                     "injected": list(out["bf16"]["injected"])},
            "f32": {"actions": np.asarray(out["f32"]["actions"]).tolist(), "entropy": [float(x) for x in out["f32"]["entropy"]]},
            "drift": drift,
        })
        print(f"obs{i}: gamma {gamma}, injected {out['bf16']['injected']}, bf16 vs f32 drift {drift:.3e}")
    doc = {"margin": MARGIN, "torch": torch.__version__, "observations": docs}
    with open(os.path.join(ROOT, "bf16.json"), "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
