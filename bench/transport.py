"""System transport figures over loopback: experience into the learner's replay, and weights out to an actor.

(a) ingest: N actor processes (N = 1, 2, 4, multiprocessing "spawn") each put realistic 20-step Transitions
    segments (frames (21, 84, 84) uint8, poses, as services.actor sends them) on their own transitions key
    as fast as Zenoh takes them (BLOCK, via bus.declare_publisher), through a router. This process runs a
    real services.learner.learner.Learner on a client session and calls its drain() in a loop without
    updates: bus.Inbox on transitions_key -> wire decode -> ReplayBuffer.add_segment, the learner's own
    ingest path. Figures: transitions inserted into replay per second over a fixed window after a
    warm-up, what the actors put in the same window, and inbox drops (inbox_full). Goal >= 20k/s.
    Two paces (--pace): "max", the actors flat out, which floods the learner (more arrives than it can
    decode, and receiving and dropping the rest costs it CPU too); and a fixed total rate (20k/s, the
    goal), which the actors hold as the real ones do by throttling on the learner's wanted_transitions
    (that throttle is not in play here: no updates run, so the bench actors pace themselves).
    Also printed: the ceiling without Zenoh, decode + Learner.ingest in one thread on a filled ring, per
    wall second and per CPU second (the CPU figure does not move with other users of the machine).
(b) weights: this process publishes the real network's state_dict (DQNLearner's online net, as
    Learner.publish_weights does: Weights.from_state_dict + WeightsPublisher.publish) every --period-ms,
    fp32 and fp16; an actor process polls a WeightsSubscriber (RingChannel(1)) between emulated ~1 ms
    steps (busy, holding the GIL as a forward pass does) and swaps with Policy.load, as services.actor
    does. Latency = swap done (time.time_ns() in the actor) - message ts, where ts is stamped when the
    publisher starts packing (before from_state_dict): the whole cost of one learner publish, as an actor
    sees it. Both ends on this machine, so one clock. Goal p99 <= 200 ms.

    .venv/bin/python bench/transport.py                      # both, defaults (~3 min)
    .venv/bin/python bench/transport.py --only ingest --actors 1,2,4 --pace 0,20000,30000 --window 10
    .venv/bin/python bench/transport.py --only weights --versions 100

The router is `python -m services.router` on a free 127.0.0.1 port, as `facefind up` starts it.
The machine's load average is printed with each section: the figures are from a shared 2-core box.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facefind_common.transport import bus, wire  # noqa: E402
from facefind_common.utils.net import free_port  # noqa: E402
from facefind_common.utils.procs import Child, service_argv  # noqa: E402

RIG = "arm"
SEGMENT_STEPS = 20  # the paper's episode cap: one segment per episode
POSE_DIM = 3  # the arm env's info["pose"] has 3 values
GOAL_TRANSITIONS_PER_S = 20_000
GOAL_WEIGHTS_P99_MS = 200.0



def start_router(endpoint: str, log: Path, timeout: float = 20.0) -> Child:
    """The router as `facefind up` runs it; returns once it says it listens (or raises)."""
    router = Child("router", service_argv("services.router", "--listen", endpoint), log)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists() and "router listening" in log.read_text(errors="replace"):
            return router
        if not router.alive:
            raise RuntimeError(f"router exited: {router.tail()}")
        time.sleep(0.05)
    router.stop()
    raise RuntimeError(f"router did not report listening within {timeout} s")


def load() -> str:
    return "load average {:.1f} {:.1f} {:.1f}".format(*os.getloadavg())


# ---------------------------------------------------------------------------------------------------------
# (a) ingest


def realistic_segment(rng: np.random.Generator, actor: str, episode: int) -> wire.Transitions:
    """A 20-step segment like Actor.segment_message builds. Frames are coarse random blocks (an image's low
    frequencies) plus noise: Zenoh does not compress, so content does not change the cost, but the bytes are
    not trivially repetitive either."""
    coarse = rng.integers(0, 256, (SEGMENT_STEPS + 1, 12, 12)).astype(np.float32)
    frames = np.kron(coarse, np.ones((7, 7), np.float32)) + rng.normal(0, 8, (SEGMENT_STEPS + 1, 84, 84))
    rewards = np.full(SEGMENT_STEPS, -0.05, np.float32)
    rewards[-1] = 1.0
    terminated = np.zeros(SEGMENT_STEPS, bool)
    terminated[-1] = True
    return wire.Transitions(
        rig=RIG, actor=actor, run="bench.0", episode=episode, first_step=0,
        frames=np.clip(frames, 0, 255).astype(np.uint8),
        actions=rng.integers(0, 8, SEGMENT_STEPS, dtype=np.uint8), rewards=rewards, terminated=terminated,
        truncated=np.zeros(SEGMENT_STEPS, bool), weights_version=np.zeros(SEGMENT_STEPS, np.int64),
        poses=rng.random((SEGMENT_STEPS + 1, POSE_DIM)).astype(np.float32), real=False,
    )


def _ingest_actor(endpoint: str, index: int, encode: bool, rate: float, ready, go, stop, sent,
                  max_s: float) -> None:
    """One actor-like publisher: `rate` segments/s, or as fast as Zenoh takes them (0). Ends by itself
    after max_s (or at `stop`)."""
    actor = f"bench-{index}"
    rng = np.random.default_rng(index)
    pool = [realistic_segment(rng, actor, episode) for episode in range(8)]
    payloads = [m.encode() for m in pool]
    with bus.open_session("client", connect=[endpoint]) as session:
        publisher = bus.declare_publisher(session, bus.transitions_key(RIG, actor))
        bus.wait_for_subscribers(publisher, 10)
        ready.set()
        go.wait(60)
        start = time.monotonic()
        deadline = start + max_s
        i = 0
        while time.monotonic() < deadline and not (i % 16 == 0 and stop.is_set()):
            if rate:  # paced: the i-th segment is due at start + i / rate
                time.sleep(max(0.0, start + i / rate - time.monotonic()))
            if encode:  # the actor's real path: one encode (with the receiver's checks) per segment
                msg = pool[i % len(pool)]
                msg.ts = 0
                publisher.put(msg.encode())
            else:
                publisher.put(payloads[i % len(payloads)])
            i += 1
            sent.value = i  # single writer; the bench samples it at the window's edges
        publisher.undeclare()


def bench_ingest(endpoint: str, learner, n_actors: int, warmup: float, window: float, encode: bool,
                 pace: float) -> dict:
    """pace: total transitions/s of all actors together, 0 = as fast as Zenoh takes them."""
    ctx = mp.get_context("spawn")  # a forked child of a process with an open session hangs in zenoh.open
    ready = [ctx.Event() for _ in range(n_actors)]
    go, stop = ctx.Event(), ctx.Event()
    sent = [ctx.RawValue("q", 0) for _ in range(n_actors)]
    max_s = warmup + window + 30  # a backstop only; `stop` ends them
    rate = pace / SEGMENT_STEPS / n_actors  # segments/s per actor
    procs = [ctx.Process(target=_ingest_actor, daemon=True,
                         args=(endpoint, i, encode, rate, ready[i], go, stop, sent[i], max_s))
             for i in range(n_actors)]
    for p in procs:
        p.start()
    deadline = time.monotonic() + 60
    while not all(e.is_set() for e in ready):
        died = any(not p.is_alive() and not e.is_set() for p, e in zip(procs, ready, strict=True))
        if died or time.monotonic() > deadline:
            stop.set()
            raise RuntimeError("bench actors did not start")
        learner.drain(0.05)

    def drops() -> int:
        return learner.counter.rejected["inbox_full"]

    go.set()
    t_warm = time.monotonic() + warmup
    while time.monotonic() < t_warm:
        learner.drain(0.02)
    t0, cpu0 = time.monotonic(), time.process_time()
    ins0, drop0, sent0 = learner.inserted, drops(), sum(s.value for s in sent)
    while time.monotonic() < t0 + window:
        learner.drain(0.02)
    dt, cpu = time.monotonic() - t0, time.process_time() - cpu0
    ins1, drop1, sent1, depth = learner.inserted, drops(), sum(s.value for s in sent), learner.inbox.qsize()
    stop.set()
    for p in procs:
        p.join(30)
        if p.is_alive():
            p.kill()
    # Empty the inbox (bounded) so the next N starts clean.
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (learner.drain(0.2) or learner.inbox.qsize()):
        pass
    return {"actors": n_actors, "pace": pace, "inserted_per_s": (ins1 - ins0) / dt,
            "sent_per_s": (sent1 - sent0) * SEGMENT_STEPS / dt, "drops": drop1 - drop0,
            "drops_per_s": (drop1 - drop0) / dt, "inbox_depth": depth, "learner_cpu": cpu / dt,
            "refused": dict(learner.refused)}


def ingest_ceiling(learner, seconds: float) -> tuple[float, float]:
    """Decode + Learner.ingest (add_segment) in this thread, no Zenoh: (transitions per wall second, per CPU
    second). The CPU figure does not move with other users of the machine; the wall one does."""
    rng = np.random.default_rng(99)
    payloads = [realistic_segment(rng, "bench-x", e).encode() for e in range(8)]
    for i in range(learner.cfg.dqn.replay_size // SEGMENT_STEPS + 1):  # fill the ring: no first-touch faults
        learner.ingest(learner.counter.decode(payloads[i % len(payloads)], expect=wire.Transitions))
    n, t0, cpu0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        learner.ingest(learner.counter.decode(payloads[n % len(payloads)], expect=wire.Transitions))
        n += 1
    return n * SEGMENT_STEPS / (time.perf_counter() - t0), n * SEGMENT_STEPS / (time.process_time() - cpu0)


def run_ingest(endpoint: str, args) -> None:
    from facefind_common.rl.dqn import DQNConfig
    from services.learner.door import DoorConfig
    from services.learner.learner import Learner, LearnerConfig

    print(f"\n(a) ingest: actors -> router -> Learner.drain() (Inbox + decode + add_segment), "
          f"{args.warmup:.0f} s warm-up, {args.window:.0f} s window; {load()}", flush=True)
    with tempfile.TemporaryDirectory() as tmp, bus.open_session("client", connect=[endpoint]) as session:
        cfg = LearnerConfig(rig=RIG, run_dir=Path(tmp) / "learner", inbox_capacity=args.inbox_capacity,
                            dqn=DQNConfig(replay_size=args.replay_size),
                            door=DoorConfig(source_rate=0, credit_margin=None))  # the bench measures the ceiling
        learner = Learner(cfg, session)
        try:
            ceiling = ingest_ceiling(learner, 3.0)
            rows = [bench_ingest(endpoint, learner, n, args.warmup, args.window, args.encode, pace)
                    for pace in args.pace for n in args.actors]
        finally:
            learner.close()
    payload = len(realistic_segment(np.random.default_rng(0), "bench-0", 0).encode())
    how = "encode each segment" if args.encode else "re-send pre-encoded payloads"
    print(f"segment: {SEGMENT_STEPS} steps, {payload} B; actors {how}; "
          f"learner inbox capacity {args.inbox_capacity}; replay {args.replay_size}")
    print(f"{'actors':>6} {'pace':>6} {'inserted/s':>11} {'put/s':>9} {'drops':>7} {'drops/s':>8} {'depth':>6} "
          f"{'learner CPU':>11}  goal >= {GOAL_TRANSITIONS_PER_S}/s (1% for the window's edges)")
    for r in rows:
        pace = f"{r['pace'] / 1e3:.0f}k" if r["pace"] else "max"
        print(f"{r['actors']:>6} {pace:>6} {r['inserted_per_s']:>11.0f} {r['sent_per_s']:>9.0f} {r['drops']:>7} "
              f"{r['drops_per_s']:>8.0f} {r['inbox_depth']:>6} {100 * r['learner_cpu']:>10.0f}%  "
              f"{'ok' if r['inserted_per_s'] >= 0.99 * GOAL_TRANSITIONS_PER_S else 'BELOW'}"
              + (f"  refused {r['refused']}" if r["refused"] else ""))
    print(f"ceiling, no Zenoh (decode + Learner.ingest in one thread): {ceiling[0]:.0f} transitions/s wall, "
          f"{ceiling[1]:.0f} per CPU second")
    print("(transitions/s; pace = what all actors together aim at, max = as fast as Zenoh takes them; put/s = "
          "what the actors put in the window; learner CPU = this process, Zenoh threads included; "
          f"{load()})", flush=True)


# ---------------------------------------------------------------------------------------------------------
# (b) weights


def _weights_actor(endpoint: str, step_ms: float, last_version: int, ready, stop, result, max_s: float) -> None:
    """An actor's weights path: poll between steps, swap with Policy.load. Ends at last_version or max_s."""
    import torch

    from facefind_common.runtime.actor import Policy

    torch.set_num_threads(1)  # as ActorConfig.torch_threads
    policy = Policy()
    swaps = []  # (version, ts, swapped_ns, poll_and_load_s)
    step_s = step_ms / 1e3
    with bus.open_session("client", connect=[endpoint]) as session, bus.WeightsSubscriber(session, RIG) as sub:
        ready.set()
        deadline = time.monotonic() + max_s
        while time.monotonic() < deadline and policy.version < last_version and not stop.is_set():
            t = time.perf_counter()
            new = sub.poll()
            if new is not None and policy.load(new):
                swaps.append((new.version, new.ts, time.time_ns(), time.perf_counter() - t))
            end = time.perf_counter() + step_s  # the emulated env step + forward pass: busy, like the real one
            while time.perf_counter() < end:
                pass
        result.put({"swaps": swaps, "refused": policy.refused, "rejected": dict(sub.counter.rejected)})


def bench_weights(session, endpoint: str, dtype: str, versions: int, warmup: int, period_ms: float,
                  step_ms: float) -> dict:
    from facefind_common.rl.dqn import DQNConfig, DQNLearner

    net = DQNLearner(DQNConfig()).online  # channels_last, exactly what Learner.publish_weights packs
    ctx = mp.get_context("spawn")
    ready, stop, result = ctx.Event(), ctx.Event(), ctx.Queue()
    last = warmup + versions
    proc = ctx.Process(target=_weights_actor, args=(endpoint, step_ms, last, ready, stop, result,
                                                    60 + last * period_ms / 1e3), daemon=True)
    proc.start()
    pack_s, size = [], 0
    with bus.WeightsPublisher(session, RIG) as publisher:
        if not ready.wait(60):
            raise RuntimeError("weights actor did not start")
        probe = bus.declare_publisher(session, bus.weights_key(RIG))  # same key: matched once the actor is
        if not bus.wait_for_subscribers(probe, 10):
            raise RuntimeError("weights actor's subscription never matched")
        probe.undeclare()
        published_ns = {}
        next_t = time.monotonic()
        for version in range(1, last + 1):
            next_t += period_ms / 1e3
            time.sleep(max(0.0, next_t - time.monotonic()))  # a rate, not a wait for anything
            stamp, t = time.time_ns(), time.perf_counter()
            weights = wire.Weights.from_state_dict(net.state_dict(), version=version, run=f"bench-{dtype}",
                                                   dtype=dtype)
            weights.ts = published_ns[version] = stamp  # 'published' = the learner starts packing
            size = publisher.publish(weights)
            pack_s.append(time.perf_counter() - t)
        try:
            out = result.get(timeout=10 + 5 * period_ms / 1e3)
        except queue.Empty:  # it missed the last version: take what it has
            stop.set()
            out = result.get(timeout=10)
    proc.join(10)
    swaps = [s for s in out["swaps"] if s[0] > warmup]
    assert all(published_ns[v] == ts for v, ts, _, _ in swaps), "ts on the wire is not the one stamped"
    lat_ms = np.array([(done - ts) / 1e6 for _, ts, done, _ in swaps])
    return {"dtype": dtype, "bytes": size, "published": versions, "swapped": len(swaps),
            "skipped": versions - len(swaps), "p50": np.percentile(lat_ms, 50) if len(lat_ms) else float("nan"),
            "p99": np.percentile(lat_ms, 99) if len(lat_ms) else float("nan"),
            "max": lat_ms.max() if len(lat_ms) else float("nan"),
            "pack_ms": 1e3 * float(np.median(pack_s[warmup:])),
            "load_ms": 1e3 * float(np.median([s[3] for s in swaps])) if swaps else float("nan"),
            "refused": out["refused"], "rejected": out["rejected"]}


def run_weights(endpoint: str, args) -> None:
    print(f"\n(b) weights: publish every {args.period_ms:.0f} ms -> router -> actor polling between "
          f"{args.step_ms:.1f} ms steps -> Policy.load; {args.warmup_versions} warm-up + {args.versions} "
          f"measured versions per dtype; {load()}", flush=True)
    with bus.open_session("client", connect=[endpoint]) as session:
        rows = [bench_weights(session, endpoint, dtype, args.versions, args.warmup_versions, args.period_ms,
                              args.step_ms) for dtype in ("float32", "float16")]
    print(f"{'dtype':>8} {'MB':>6} {'swapped':>8} {'skipped':>8} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
          f"{'pack ms':>8} {'poll+load ms':>12}  goal p99 <= {GOAL_WEIGHTS_P99_MS:.0f} ms")
    for r in rows:
        print(f"{r['dtype']:>8} {r['bytes'] / 1e6:>6.2f} {r['swapped']:>8} {r['skipped']:>8} {r['p50']:>7.1f} "
              f"{r['p99']:>7.1f} {r['max']:>7.1f} {r['pack_ms']:>8.1f} {r['load_ms']:>12.1f}  "
              f"{'ok' if r['p99'] <= GOAL_WEIGHTS_P99_MS else 'ABOVE'}"
              + (f"  refused {r['refused']}" if r["refused"] else "")
              + (f"  rejected {r['rejected']}" if r["rejected"] else ""))
    print(f"(latency = actor swap done - stamp before from_state_dict; pack = from_state_dict + encode + put on "
          f"the publisher, median; poll+load = decode + load_state_dict in the actor, median; {load()})",
          flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=("ingest", "weights"))
    p.add_argument("--actors", default="1,2,4", help="actor process counts for (a)")
    p.add_argument("--warmup", type=float, default=3.0, help="(a) seconds before the window")
    p.add_argument("--window", type=float, default=10.0, help="(a) measured seconds")
    p.add_argument("--pace", default="0,20000",
                   help="(a) total transitions/s of all actors, comma list; 0 = as fast as Zenoh takes them")
    p.add_argument("--encode", action="store_true", help="(a) actors encode every segment (default: pre-encoded)")
    p.add_argument("--inbox-capacity", type=int, default=4096, help="(a) the learner's (LearnerConfig default)")
    p.add_argument("--replay-size", type=int, default=50_000, help="(a) DQNConfig default")
    p.add_argument("--versions", type=int, default=100, help="(b) measured versions per dtype")
    p.add_argument("--warmup-versions", type=int, default=5)
    p.add_argument("--period-ms", type=float, default=200.0)
    p.add_argument("--step-ms", type=float, default=1.0, help="(b) emulated actor step between polls")
    args = p.parse_args()
    args.actors = [int(n) for n in args.actors.split(",")]
    args.pace = [float(x) for x in args.pace.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = start_router(endpoint, Path(tmp) / "router.log")
        try:
            print(f"router {endpoint}; {os.cpu_count()} cores; {load()}")
            if args.only in (None, "ingest"):
                run_ingest(endpoint, args)
            if args.only in (None, "weights"):
                run_weights(endpoint, args)
        finally:
            router.stop()


if __name__ == "__main__":
    main()
