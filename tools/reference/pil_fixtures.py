#!/usr/bin/env python3
"""Pillow resize fixtures: seeded RGB inputs and Pillow's `Image.resize` of each, bicubic and
bilinear, for shapes where Pillow 13's pass order differs (the width grows while the height
shrinks: vertical pass first) and where it does not. `crates/vla-models/tests/pil_resize.rs`
checks `vla_models::image::pil_resize` against them bit for bit.

    pip install pillow numpy
    python3 tools/reference/pil_fixtures.py   # writes tests/fixtures/pil/
"""
import json
import os

import numpy as np
import PIL
from PIL import Image

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "fixtures", "pil")
# (input w, h) -> output (w, h): narrow and tall to square (vertical first), wide and short to
# square and a plain shrink (horizontal first).
CASES = [((20, 30), (24, 24)), ((30, 20), (24, 24)), ((40, 36), (24, 18))]
FILTERS = {"bicubic": Image.BICUBIC, "bilinear": Image.BILINEAR}


def main():
    os.makedirs(OUT, exist_ok=True)
    rng = np.random.default_rng(7)
    cases = []
    for (w, h), (ow, oh) in CASES:
        src = f"in_{w}x{h}.png"
        im = Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        im.save(os.path.join(OUT, src))
        for name, f in FILTERS.items():
            out = f"{name}_{w}x{h}_to_{ow}x{oh}.png"
            im.resize((ow, oh), f).save(os.path.join(OUT, out))
            cases.append({"input": src, "filter": name, "size": [ow, oh], "expected": out})
    with open(os.path.join(OUT, "cases.json"), "w") as fh:
        json.dump({"pillow": PIL.__version__, "cases": cases}, fh, indent=1)
        fh.write("\n")


if __name__ == "__main__":
    main()
