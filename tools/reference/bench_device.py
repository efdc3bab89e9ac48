"""`--device` for the bench_*_torch.py timing scripts: the torch device and a `sync()` to call before each timer read.

`vla-bench <target> --torch` passes `--device cpu` or `--device cuda:N`. On the CPU `sync()` does nothing, so
the CPU path is what it was before the flag existed. On CUDA it is `torch.cuda.synchronize(device)`: the GPU runs
asynchronously, so a timer read without it would time the kernel launches, not the work.

No `torch.set_default_device`: it routes every torch call through a Python function mode, a per-call cost that
would slow the very baseline being timed. The reference modules take the device explicitly instead.
"""

from __future__ import annotations

import sys

import torch


def setup_device(name: str):
    """`name` ("cpu", "cuda", "cuda:N") -> (torch.device, sync). Exits with a message if CUDA is asked for but absent."""
    device = torch.device(name)
    if device.type == "cpu":
        return device, lambda: None
    if device.type != "cuda":
        sys.exit(f"--device {name}: only cpu and cuda[:N] are supported")
    if not torch.cuda.is_available():
        sys.exit(f"--device {name}: CUDA is not available to this PyTorch ({torch.__version__})")
    if device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    if device.index >= torch.cuda.device_count():
        sys.exit(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    torch.cuda.set_device(device)  # so library code that asks for "the current device" gets this one

    def sync():
        torch.cuda.synchronize(device)

    return device, sync
