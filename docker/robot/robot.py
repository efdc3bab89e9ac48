#!/usr/bin/env python3
"""The robot: a fixed-rate control loop over gRPC `Session`, on clients/python/vla_client.py's stubs.

Usage:  python3 robot.py --server vla-server:50051 --hz 10 --steps 150 --deadline-ms 400

Tick t starts at start + t/hz. It sends observation t on the open Session stream and waits at
most --deadline-ms for chunk t, then executes that chunk's first action. It executes only a
chunk whose timestep is t: a chunk for another timestep is stale, logged and dropped, never
executed. When chunk t does not come in time (or the stream fails) the arm holds (nothing is
executed for t), the stream and its channel are torn down, and the next tick connects afresh.
Time goes on while holding: a held timestep is never executed later, so none runs twice.

Every event is one JSON line on stdout (`wall` is time.time()):
  start {server, hz, steps, deadline_ms}   ready {model, waited_s}
  connect {t, link}                        exec {t, link, chunk_t, latency_ms, action}
  hold {t, link, reason}                   stale {t, link, chunk_t}
  done {executed, held, stale, links, duplicates}
"""

import argparse
import json
import queue
import random
import threading
import time

import grpc
import vla_client  # clients/python: compiles proto/ at start-up

CHANNEL_OPTIONS = [
    ("grpc.enable_retries", 0),
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.min_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 500),
]


def log(event, **kv):
    print(json.dumps({"event": event, "wall": round(time.time(), 3), **kv}), flush=True)


class Link:
    """One channel and one Session stream; answers pass through a queue so each wait has a deadline."""

    def __init__(self, pb_grpc, server, metadata, n):
        self.n = n
        self.channel = grpc.insecure_channel(server, options=CHANNEL_OPTIONS)
        self.outbox = queue.Queue()
        self.inbox = queue.Queue()
        stub = pb_grpc.PolicyServiceStub(self.channel)
        self.call = stub.Session(self._requests(), metadata=metadata)
        threading.Thread(target=self._read, daemon=True).start()

    def _requests(self):
        while True:
            obs = self.outbox.get()
            if obs is None:
                return
            yield obs

    def _read(self):
        try:
            for chunk in self.call:
                self.inbox.put(("chunk", chunk))
            self.inbox.put(("error", "stream ended"))
        except grpc.RpcError as e:
            self.inbox.put(("error", f"{e.code().name}: {e.details()}"))
        except Exception as e:  # noqa: BLE001 - a reader thread must report, not die silently
            self.inbox.put(("error", repr(e)))

    def close(self):
        self.outbox.put(None)
        self.call.cancel()
        self.channel.close()


def wait_for_model(pb, pb_grpc, server, metadata, want, limit_s):
    """ListModels until a ready model answers (bounded by limit_s)."""
    t0 = time.time()
    last = None
    while time.time() - t0 < limit_s:
        try:
            with grpc.insecure_channel(server, options=CHANNEL_OPTIONS) as ch:
                models = pb_grpc.PolicyServiceStub(ch).ListModels(pb.ListModelsRequest(), metadata=metadata, timeout=2).models
            ready = [m for m in models if m.state == pb.MODEL_STATE_READY and (not want or m.name == want)]
            if ready:
                return ready[0], time.time() - t0
            last = f"not ready: {[m.name for m in models]}"
        except grpc.RpcError as e:
            last = f"{e.code().name}: {e.details()}"
        time.sleep(0.25)
    raise SystemExit(f"robot: no ready model at {server} after {limit_s} s ({last})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--model", default="")
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--deadline-ms", type=float, default=400.0)
    ap.add_argument("--ready-timeout-s", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--instruction", default="pick up the black bowl")
    args = ap.parse_args()
    metadata = []

    pb, pb_grpc = vla_client.load_stubs()
    log("start", server=args.server, hz=args.hz, steps=args.steps, deadline_ms=args.deadline_ms)
    info, waited = wait_for_model(pb, pb_grpc, args.server, metadata, args.model, args.ready_timeout_s)
    log("ready", model=info.name, waited_s=round(waited, 2))

    rng = random.Random(args.seed)
    size = info.image_size or 224
    # A few synthetic camera frames, reused: generating 224x224 noise every tick costs more than a tick.
    frames = [[pb.Image(raw=pb.RawImage(data=rng.randbytes(size * size * 3), height=size, width=size, channels=3)) for _ in info.cameras]
              for _ in range(4)]
    proprio_dim = info.proprio_dim if info.HasField("proprio_dim") else 0

    period = 1.0 / args.hz
    deadline = args.deadline_ms / 1000.0
    link, links = None, 0
    executed, held, stale = [], [], 0
    start = time.monotonic()
    for t in range(args.steps):
        # Fixed rate: tick t starts at start + t * period (a late tick starts at once).
        delay = start + t * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if link is None:
            links += 1
            try:
                link = Link(pb_grpc, args.server, metadata, links)
                log("connect", t=t, link=links)
            except Exception as e:  # noqa: BLE001
                log("hold", t=t, link=links, reason=f"connect: {e!r}")
                held.append(t)
                continue
        obs = pb.Observation(model=info.name, instruction=args.instruction, images=frames[t % len(frames)],
                             proprio=[rng.uniform(-1, 1) for _ in range(proprio_dim)], timestep=t, timestamp=time.time())
        sent = time.monotonic()
        link.outbox.put(obs)
        reason = None
        while reason is None:
            left = sent + deadline - time.monotonic()
            try:
                kind, item = link.inbox.get(timeout=max(left, 0.0))
            except queue.Empty:
                reason = f"no chunk within {args.deadline_ms:.0f} ms"
                break
            if kind == "error":
                reason = item
            elif item.timestep != t:
                stale += 1
                log("stale", t=t, link=link.n, chunk_t=item.timestep)
            else:
                latency = (time.monotonic() - sent) * 1000.0
                action = [round(a, 6) for a in item.actions[: item.shape[1]]] if len(item.shape) == 2 else list(item.actions[:7])
                executed.append(t)
                log("exec", t=t, link=link.n, chunk_t=item.timestep, latency_ms=round(latency, 1), action=action)
                break
        if reason is not None:
            # Hold: execute nothing for t; drop this stream and its channel, reconnect next tick.
            held.append(t)
            log("hold", t=t, link=link.n, reason=reason)
            link.close()
            link = None
    if link is not None:
        link.close()
    duplicates = len(executed) - len(set(executed))
    log("done", executed=len(executed), held=len(held), stale=stale, links=links, duplicates=duplicates)


if __name__ == "__main__":
    main()
