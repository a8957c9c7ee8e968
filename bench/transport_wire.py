"""Wire and transport figures: Transitions encode/decode rate, and pub/sub throughput over loopback.

    .venv/bin/python bench/transport_wire.py                 # everything, defaults
    .venv/bin/python bench/transport_wire.py --only wire     # encode/decode only
    .venv/bin/python bench/transport_wire.py --only bus --messages 3000

The bus figures use three processes, as deployed: a router (this process), an actor-like publisher and a
learner-like subscriber (both started with multiprocessing "spawn": forking a process with an open Zenoh
session hangs). The subscriber takes samples through bus.Inbox and, with --decode, decodes each one.
The system's goal is >= 20k transitions/s into replay.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np

from facefind_common.transport import bus, wire
from facefind_common.utils.net import free_port


def make_transitions(steps: int, seed: int = 0) -> wire.Transitions:
    rng = np.random.default_rng(seed)
    return wire.Transitions(
        rig="arm", actor="bench", episode=seed, frames=rng.integers(0, 256, (steps + 1, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 8, steps, dtype=np.uint8), rewards=np.full(steps, -0.05, np.float32),
        terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool),
        weights_version=np.zeros(steps, np.int64), priorities=np.ones(steps, np.float32),
    )


def bench_wire(steps: int, seconds: float) -> None:
    msg = make_transitions(steps)
    payload = msg.encode()
    for name, fn in (("encode", msg.encode), ("decode", lambda: wire.decode(payload)),
                     ("decode+copy", lambda: np.array(wire.decode(payload).frames))):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            fn()
            n += 1
        rate = n / (time.perf_counter() - t0)
        print(f"wire {name:12s} T={steps}: {rate:8.0f} msg/s = {rate * steps:9.0f} transitions/s "
              f"= {rate * len(payload) / 1e6:7.0f} MB/s  ({len(payload)} B/msg)")



def _subscriber(endpoint, n, decode, extra, ready, result):
    with bus.open_session("client", connect=[endpoint], extra=extra) as session, \
            bus.Inbox(session, bus.transitions_key("arm"), capacity=4096, expect=wire.Transitions) as inbox:
        ready.set()
        got, steps, first, last = 0, 0, None, None
        deadline = time.monotonic() + 120
        while got + inbox.counter.rejected["inbox_full"] < n and time.monotonic() < deadline:
            item = inbox.get_raw(timeout=1.0)
            if item is None:
                if first is not None and time.perf_counter() - last > 2.0:
                    break  # the rest was lost on the way (DROP)
                continue
            first = first or time.perf_counter()
            if decode:
                msg = inbox.counter.decode(item[1], expect=wire.Transitions)
                steps += msg.n_steps if msg is not None else 0
            got += 1
            last = time.perf_counter()
        result.put({"got": got, "steps": steps, "dropped": inbox.counter.rejected["inbox_full"],
                    "seconds": (last - first) if got > 1 else float("nan")})


def _publisher(endpoint, n, steps, congestion, extra, go, result):
    payloads = [make_transitions(steps, seed=i).encode() for i in range(8)]
    with bus.open_session("client", connect=[endpoint], extra=extra) as session:
        publisher = session.declare_publisher(bus.transitions_key("arm", "bench"),
                                              congestion_control=getattr(bus.zenoh.CongestionControl, congestion))
        bus.wait_for_subscribers(publisher, 10)
        go.wait(30)
        t0 = time.perf_counter()
        for i in range(n):
            publisher.put(payloads[i % len(payloads)])
        result.put({"put_seconds": time.perf_counter() - t0, "bytes": len(payloads[0])})


def bench_bus(n: int, steps: int, decode: bool, congestion: str, shm: bool) -> None:
    ctx = mp.get_context("spawn")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    extra = {"transport/shared_memory/enabled": shm}
    with bus.open_session("router", listen=[endpoint], extra=extra):
        ready, go, sub_result, pub_result = ctx.Event(), ctx.Event(), ctx.Queue(), ctx.Queue()
        sub = ctx.Process(target=_subscriber, args=(endpoint, n, decode, extra, ready, sub_result))
        sub.start()
        ready.wait(30)
        pub = ctx.Process(target=_publisher, args=(endpoint, n, steps, congestion, extra, go, pub_result))
        pub.start()
        go.set()
        p, s = pub_result.get(timeout=120), sub_result.get(timeout=150)
        pub.join(30)
        sub.join(30)
    rate = s["got"] / s["seconds"]
    print(f"bus {congestion:5s} shm={'on ' if shm else 'off'} decode={'yes' if decode else 'no '} T={steps}: "
          f"{rate:7.0f} msg/s = {rate * steps:8.0f} transitions/s = {rate * p['bytes'] / 1e6:6.0f} MB/s; "
          f"received {s['got']}/{n}, inbox drops {s['dropped']}, publisher done in {p['put_seconds']:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--only", choices=("wire", "bus"))
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=2.0, help="per wire measurement")
    parser.add_argument("--messages", type=int, default=3000, help="per bus measurement")
    args = parser.parse_args()
    if args.only in (None, "wire"):
        bench_wire(args.steps, args.seconds)
    if args.only in (None, "bus"):
        for decode, congestion, shm in ((False, "BLOCK", True), (False, "BLOCK", False), (True, "BLOCK", True),
                                        (False, "DROP", True)):
            bench_bus(args.messages, args.steps, decode, congestion, shm)


if __name__ == "__main__":
    main()
