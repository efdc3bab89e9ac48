#!/usr/bin/env python3
"""Generate the π0 real-time-chunking (RTC) fixture, tests/fixtures/pi0/rtc.json.

    python3 tools/reference/pi0_rtc_fixtures.py        # needs tests/fixtures/pi0/ (pi0_fixtures.py)

Guided Euler sampling in π0's own time convention (issue 22), with torch.autograd through the
reference action expert (`Pi0Ref.velocity`) for the vector–Jacobian product:
    x_τ = τ·noise + (1−τ)·A, τ from 1 to 0, x ← x + dt·v', dt = −1/steps
    Â = x_τ − τ·v(x_τ);  e = W ⊙ (A_prev − Â);  c = (∂Â/∂x_τ)ᵀ e
    v' = v − w·c,  w = min(β, τ/(1−τ) · (τ² + (1−τ)²)/τ²)  (β at τ = 1)
W[i, j] = prefix weight of step i (1 below d, decaying to 0 at s: openpi's get_prefix_weights)
for the committed rows i and the robot's action dims j; 0 on padding columns.
A_prev are the un-normalized committed actions (the answer to observation 1, from step 10 on),
normalized as the server does: (a − mean) / (std + 1e-6).
The served chunk copies the d frozen rows from A_prev; `served` is that, `guided` the raw output.
Deterministic: one thread, the committed noise.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pi0_ref import Pi0Ref  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../tests/fixtures/pi0")
DELAY, HORIZON_S, BETA, STEPS, SHIFT = 5, 25, 5.0, 10, 10


def prefix_weights(schedule: str, start: int, end: int, total: int) -> np.ndarray:
    """openpi's get_prefix_weights: 1 below `start`, (end − i)/(end − start + 1) shaped, 0 from `end`."""
    start = min(start, end)
    i = np.arange(total)
    if schedule == "ones":
        w = np.ones(total)
    elif schedule == "zeros":
        w = (i < start).astype(float)
    else:
        w = np.clip((start - 1 - i) / (end - start + 1) + 1, 0, 1)
        if schedule == "exp":
            w = w * np.expm1(w) / (math.e - 1)
    return np.where(i >= end, 0.0, w)


def guidance_weight(tau: float, beta: float) -> float:
    if tau >= 1.0 or tau <= 0.0:
        return beta
    return min(beta, tau / (1 - tau) * (tau**2 + (1 - tau) ** 2) / tau**2)


def rtc_sample(ref: Pi0Ref, pre, state, noise, a_prev, w, steps: int, beta: float):
    velocity = Pi0Ref.velocity.__wrapped__  # the same forward, without its no_grad
    dt = torch.tensor(-1.0 / steps, dtype=torch.float32)
    t = torch.tensor(1.0, dtype=torch.float32)
    x = noise
    while t >= -dt / 2:
        xg = x.detach().requires_grad_(True)
        with torch.enable_grad():
            v = velocity(ref, pre, state, xg, t)
            a_hat = xg - t * v
            e = w * (a_prev - a_hat.detach())
            (c,) = torch.autograd.grad((a_hat * e).sum(), xg)
        x = (x + dt * (v.detach() - guidance_weight(float(t), beta) * c)).detach()
        t = t + dt
    return x


def main():
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    ref = Pi0Ref(os.path.join(OUT, "tiny"))
    exp = json.load(open(os.path.join(OUT, "expected.json")))
    obs = exp["observations"][0]
    images = [Image.open(os.path.join(OUT, f)) for f in obs["images"]]
    noise = torch.from_numpy(np.load(os.path.join(OUT, "obs0_noise.npy")))
    state = ref.normalize_state(obs["state"])
    committed = np.asarray(next(c for c in exp["observations"][1]["cases"] if c["name"] == "off")["actions"])[SHIFT:]
    rows, dims = committed.shape
    mean = np.pad(ref.act_mean, (0, ref.A - len(ref.act_mean)))[:dims]
    std = np.pad(ref.act_std, (0, ref.A - len(ref.act_std)), constant_values=1.0)[:dims]
    a_prev = np.zeros((ref.H, ref.A), dtype=np.float32)
    a_prev[:rows, :dims] = ((committed - mean) / (std + 1e-6)).astype(np.float32)
    cases = []
    pre = ref.prefix(images, obs["instruction"])
    for schedule in ("exp", "linear"):
        w = np.zeros((ref.H, ref.A), dtype=np.float32)
        w[:rows, :dims] = prefix_weights(schedule, DELAY, min(HORIZON_S, rows), ref.H)[:rows, None]
        x = rtc_sample(ref, pre, state, noise, torch.from_numpy(a_prev), torch.from_numpy(w), STEPS, BETA)
        guided = ref.unnormalize(x)
        served = guided.copy()
        served[:DELAY] = committed[:DELAY]
        cases.append({"schedule": schedule, "guided": guided.tolist(), "served": served.tolist()})
    unguided = ref.unnormalize(ref.sample(pre, state, noise, STEPS))
    for c in cases:
        g = np.asarray(c["guided"])
        print(c["schedule"], "frozen miss guided", float(np.abs(g[:DELAY] - committed[:DELAY]).max()),
              "unguided", float(np.abs(unguided[:DELAY] - committed[:DELAY]).max()))
    out = {"observation": 0, "prev_actions": committed.tolist(), "delay_steps": DELAY, "execution_horizon": HORIZON_S,
           "max_guidance": BETA, "steps": STEPS, "unguided": unguided.tolist(), "cases": cases}
    json.dump(out, open(os.path.join(OUT, "rtc.json"), "w"))
    print("rtc.json bytes", os.path.getsize(os.path.join(OUT, "rtc.json")))


if __name__ == "__main__":
    main()
