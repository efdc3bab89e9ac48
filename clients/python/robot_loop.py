#!/usr/bin/env python3
"""A simulated robot in the loop against a vla-serve `Session` (issue 22's real-time chunking).

Setup:  pip install grpcio grpcio-tools
Usage:  python3 clients/python/robot_loop.py --server 127.0.0.1:50051 --hz 20 --delay 3 --every 4

The robot runs at a fixed control rate on a virtual clock: every `--every` steps it sends the
observation of that step; the answer lands `--delay` steps later (the inference delay d, stated
to the server as `delay_steps`; `--estimate` sends `control_hz` instead and lets the server turn
its measured latency into d), while the robot keeps executing the chunk it has. It then switches
to the new chunk, indexing it by its own clock: row = step - timeline.start_timestep. The first
`timeline.frozen_steps` rows of each answer are the actions it already executed, exactly.

It runs twice, plain switching and joined (cross-fade, or RTC with `--rtc` on a pi0 model), and
prints the largest jump between consecutive executed actions around the switches for each.
"""

import argparse
import json
import random

import grpc

from vla_client import frame, load_stubs, pick_model


def frames(pb, info, args, join, rng_seed):
    rng = random.Random(rng_seed)
    size = info.image_size or 224
    images = [frame(pb, size, rng) for _ in info.cameras]
    proprio = [rng.uniform(-0.5, 0.5) for _ in range(info.proprio_dim)] if info.HasField("proprio_dim") else []
    for k in range(args.chunks):
        t = k * args.every
        obs = pb.Observation(model=info.name, instruction=args.instruction, images=images,
                             proprio=[p + 0.05 * ((t + i) * 0.3 % 6.28 - 3.14) / 3.14 for i, p in enumerate(proprio)],
                             timestep=t, seed=t + 1)
        if join:
            if args.estimate:
                obs.control_hz = args.hz
            else:
                obs.delay_steps = args.delay
            if args.rtc:
                obs.rtc.CopyFrom(pb.RtcOverrides(schedule=pb.SCHEDULE_EXP, max_guidance=args.beta))
            else:
                obs.crossfade.CopyFrom(pb.CrossfadeOverrides(schedule=pb.SCHEDULE_LINEAR))
        yield obs


def run(stub, pb, info, args, join, metadata):
    executed, switches, current, frozen_exact = [], [], None, True
    for chunk in stub.Session(frames(pb, info, args, join, args.seed), metadata=metadata, timeout=600):
        if chunk.HasField("error"):
            raise SystemExit(f"frame {chunk.timestep}: {chunk.error.code}: {chunk.error.message}")
        width = chunk.shape[1]
        rows = [list(chunk.actions[i:i + width]) for i in range(0, len(chunk.actions), width)]
        t, tl = chunk.timestep, chunk.timeline
        switch = t if current is None else t + (tl.delay_steps if join else args.delay)
        while len(executed) < switch:
            start, prev = current
            executed.append(prev[len(executed) - start])
        frozen_exact &= all(executed[t + i] == rows[i] for i in range(tl.frozen_steps))
        switches.append(switch)
        current = (tl.start_timestep, rows)
    start, last = current
    while len(executed) < start + len(last):
        executed.append(last[len(executed) - start])
    jump = lambda a, b: max(abs(x - y) for x, y in zip(a, b))  # noqa: E731
    at_switches = [max(jump(executed[s + i - 1], executed[s + i]) for i in range(2)) for s in switches[1:]]
    return {"steps": len(executed), "max_jump": round(max(at_switches), 5), "frozen_exact": frozen_exact}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--model", default="")
    ap.add_argument("--instruction", default="pick up the black bowl")
    ap.add_argument("--hz", type=float, default=20.0)
    ap.add_argument("--delay", type=int, default=3, help="d, the inference delay in control steps")
    ap.add_argument("--every", type=int, default=4, help="control steps between observations")
    ap.add_argument("--chunks", type=int, default=12)
    ap.add_argument("--estimate", action="store_true", help="send control_hz and let the server estimate d")
    ap.add_argument("--rtc", action="store_true", help="RTC guidance (pi0) instead of a cross-fade")
    ap.add_argument("--beta", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--token", default="")
    args = ap.parse_args()
    pb, pb_grpc = load_stubs()
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else []
    with grpc.insecure_channel(args.server) as channel:
        stub = pb_grpc.PolicyServiceStub(channel)
        info = pick_model(stub, pb, args.model, metadata)
        plain = run(stub, pb, info, args, False, metadata)
        joined = run(stub, pb, info, args, True, metadata)
    print(json.dumps({"model": info.name, "plain": plain, "joined": joined}))


if __name__ == "__main__":
    main()
