#!/usr/bin/env python3
"""A vla-serve gRPC client (grpcio) that runs a short control loop.

Setup:  pip install grpcio grpcio-tools
Usage:  python3 clients/python/vla_client.py --server 127.0.0.1:50051 --steps 20

A frame the server cannot answer (bad input, unknown model, queue full, deadline) comes back
as a chunk with `error` set (code, message, field); the loop reports it on stderr, counts it
in the summary's `errors`, and goes on with the next frame.

The stubs are generated from proto/vla/v1/policy.proto at start-up (into a temp dir), so the
repository holds no generated code. The loop sends synthetic frames, so the demo model's
actions are as meaningless as its weights; swap `frame()` for real cameras.
"""

import argparse
import importlib
import json
import os
import pathlib
import random
import sys
import tempfile
import time

import grpc
from grpc_tools import protoc

PROTO_ROOT = pathlib.Path(__file__).resolve().parents[2] / "proto"


def load_stubs():
    """Compiles the proto and imports (policy_pb2, policy_pb2_grpc)."""
    out = tempfile.mkdtemp(prefix="vla-proto-")
    proto = PROTO_ROOT / "vla" / "v1" / "policy.proto"
    include = pathlib.Path(protoc.__file__).parent / "_proto"
    rc = protoc.main(["protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={out}",
                      f"--grpc_python_out={out}", str(proto)])
    if rc != 0:
        raise SystemExit(f"protoc failed on {proto} (exit {rc})")
    sys.path.insert(0, out)
    return importlib.import_module("vla.v1.policy_pb2"), importlib.import_module("vla.v1.policy_pb2_grpc")


def frame(pb, size, rng):
    """A synthetic RGB camera frame as a raw uint8 image."""
    data = bytes(rng.randrange(256) for _ in range(size * size * 3))
    return pb.Image(raw=pb.RawImage(data=data, height=size, width=size, channels=3))


def observations(pb, info, steps, instruction, seed, bad_frames=()):
    """Synthetic frames; those in `bad_frames` carry a NaN proprio (or an empty instruction
    for a model without proprio) to show how the server answers a bad frame."""
    rng = random.Random(seed)
    size = info.image_size or 224
    for t in range(steps):
        obs = pb.Observation(
            model=info.name,
            instruction=instruction,
            images=[frame(pb, size, rng) for _ in info.cameras],
            proprio=[rng.uniform(-1, 1) for _ in range(info.proprio_dim)] if info.HasField("proprio_dim") else [],
            trace=True,
            timestep=t,
            timestamp=time.time(),
        )
        if t in bad_frames:
            if obs.proprio:
                obs.proprio[0] = float("nan")
            else:
                obs.instruction = ""
        yield obs


def pick_model(stub, pb, name, metadata):
    """The named model's info (the first one served when `name` is empty)."""
    models = stub.ListModels(pb.ListModelsRequest(), metadata=metadata, timeout=10).models
    info = next((m for m in models if m.name == name), None) if name else models[0]
    if info is None:
        raise SystemExit(f"no model {name!r}; serving {[m.name for m in models]}")
    return info


def frame_error(chunk):
    """The chunk's per-frame error as a dict, or None when the frame was answered."""
    if not chunk.HasField("error"):
        return None
    e = chunk.error
    return {"timestep": chunk.timestep, "code": e.code, "field": e.field, "message": e.message}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--instruction", default="pick up the black bowl")
    ap.add_argument("--model", default="")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--token", default=os.environ.get("VLA_SERVE_AUTH_TOKEN", ""))
    ap.add_argument("--bad-frame", type=int, action="append", default=[],
                    help="send a NaN proprio at this timestep (repeatable), to see the per-frame error")
    args = ap.parse_args()

    pb, pb_grpc = load_stubs()
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else []
    with grpc.insecure_channel(args.server) as channel:
        stub = pb_grpc.PolicyServiceStub(channel)
        info = pick_model(stub, pb, args.model, metadata)
        started = time.time()
        timesteps, shapes, injected, errors, alerts, entropies = [], set(), 0, [], 0, []
        frames = observations(pb, info, args.steps, args.instruction, args.seed, set(args.bad_frame))
        for chunk in stub.Session(frames, metadata=metadata, timeout=120):
            timesteps.append(chunk.timestep)
            error = frame_error(chunk)
            if error is not None:
                errors.append(error)
                print(f"frame {error['timestep']}: {error['code']}: {error['message']}", file=sys.stderr)
                continue
            shapes.add(tuple(chunk.shape))
            injected += sum(layer.injected for layer in chunk.trace.layers)
            # Every answered chunk says how sure the policy was (no trace needed).
            alerts += chunk.needs_attention
            if chunk.uncertainty.computed:
                entropies.append(chunk.uncertainty.mean_entropy)
        elapsed = time.time() - started
    print(json.dumps({
        "model": info.name,
        "steps": len(timesteps),
        "in_order": timesteps == list(range(args.steps)),
        "shapes": sorted(list(s) for s in shapes),
        "injected_layers": injected,
        "errors": errors,
        "needs_attention": alerts,
        "mean_entropy": round(sum(entropies) / len(entropies), 4) if entropies else None,
        "hz": round(len(timesteps) / elapsed, 2) if elapsed > 0 else None,
    }))


if __name__ == "__main__":
    main()
