"""Learner throughput: the full update step against the network's raw compute peak, and what speeds it up.

(a) full step: sample from a filled replay, numpy -> torch, forward, backward, Adam step, periodic target
    sync (DQNLearner.update, the function both the single-process loop and the distributed learner call);
(b) raw peak: DQNLearner.update_tensors on resident tensors (no replay, no conversion);
(c) a / b, goal >= 0.7.
Then variants: torch threads, channels_last, fused Adam, torch.compile, where uint8 -> float happens, how
the replay gathers a batch, and which grad mode acting uses. Kept as defaults (DQNLearner, DQNConfig):
channels_last weights, 1 torch thread, uint8 -> float inside the network, fancy-index gathering, acting
under inference_mode. Fused Adam is measured but not kept (gain at noise level; see dqn._adam).

Timings interleave (a) and (b) in short chunks and take the median chunk, so drift from other users of the
machine hits both alike. Each figure is given twice: per wall-clock second and per CPU second of this
process (time.process_time). On a machine shared with other jobs the wall figure swings by 2-5x between
runs; with one thread the CPU figure does not (it excludes time spent waiting for a core), so decisions
between variants use it. With two threads the CPU figure counts both threads, so there only wall counts.

    .venv/bin/python bench/learner.py            # full table (~2 min on 2 cores)
    .venv/bin/python bench/learner.py --quick    # fewer repetitions
    .venv/bin/python bench/learner.py --compile  # also torch.compile (adds ~1 min of compilation)
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facefind_common.dqn import DQNConfig, DQNLearner, make_replay  # noqa: E402
from facefind_common.replay import ReplayBuffer, Segment  # noqa: E402

SEGMENT_STEPS = 20  # the paper's episode cap: one segment per episode


def filled_replay(cfg: DQNConfig, rng: np.random.Generator) -> ReplayBuffer:
    replay = make_replay(cfg)
    while replay.slots_written < replay.capacity + 3 * SEGMENT_STEPS:  # full and wrapped
        t = SEGMENT_STEPS
        replay.add_segment(Segment(
            frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
            actions=rng.integers(0, 8, t), rewards=np.full(t, -0.05, np.float32),
            terminated=np.eye(1, t, t - 1, dtype=bool)[0], truncated=np.zeros(t, bool)))
    return replay


def resident_batch(learner: DQNLearner, batch_size: int, rng: np.random.Generator):
    g = torch.Generator().manual_seed(int(rng.integers(2**31)))
    return (torch.randint(0, 256, (batch_size, 84, 84), dtype=torch.uint8, generator=g),
            torch.randint(0, 8, (batch_size,), generator=g), torch.full((batch_size,), -0.05),
            torch.randint(0, 256, (batch_size, 84, 84), dtype=torch.uint8, generator=g),
            torch.full((batch_size,), 0.99), torch.ones(batch_size))


def interleaved(fns: dict, chunk: int, reps: int) -> dict:
    """{name: (wall s, cpu s)} per call of each fn: medians over alternating chunks of `chunk` calls."""
    for fn in fns.values():  # warm-up (allocator, MKL-DNN primitive caches)
        for _ in range(3):
            fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(chunk):
                fn()
            wall[k].append((time.perf_counter() - w0) / chunk)
            cpu[k].append((time.process_time() - c0) / chunk)
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in fns}


def learner_for(cfg: DQNConfig, channels_last: bool = True, fused: bool = False) -> DQNLearner:
    learner = DQNLearner(cfg)  # channels_last weights, foreach Adam: the defaults
    if not channels_last:
        learner.online.to(memory_format=torch.contiguous_format)
        learner.target.to(memory_format=torch.contiguous_format)
    if fused:
        learner.optimizer = torch.optim.Adam(learner.online.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)
    return learner


def full_vs_raw(cfg, replay, rng, chunk, reps, **variant) -> dict:
    learner = learner_for(cfg, **variant)
    sample_rng = np.random.default_rng(1)
    resident = resident_batch(learner, cfg.batch_size, rng)
    return interleaved({
        "full": lambda: learner.update(replay.sample(cfg.batch_size, sample_rng)),
        "raw": lambda: learner.update_tensors(*resident),
    }, chunk, reps)


def conversion_variants(cfg, rng, chunk, reps) -> dict:
    """Forward+backward+step of the online net alone, with the uint8 -> float32 scaling done in different
    places. Same network, same optimiser; only the conversion moves."""
    learner = DQNLearner(cfg)
    net, opt = learner.online, learner.optimizer
    b = cfg.batch_size
    u8 = torch.randint(0, 256, (b, 1, 84, 84), dtype=torch.uint8)
    u8_np = u8.numpy()
    f32 = u8.float() / 255

    def step(q):
        loss = q.square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return interleaved({
        "in net: x.float().mul_(1/255)  [default]": lambda: step(net(u8)),
        "in net: x.float() / 255": lambda: step(net.q_from_scaled(u8.float() / 255)),
        "in numpy at sampling (4x bytes gathered)": lambda: step(
            net.q_from_scaled(torch.from_numpy(u8_np.astype(np.float32) * np.float32(1 / 255)))),
        "resident float32 (no conversion)": lambda: step(net.q_from_scaled(f32)),
    }, chunk, reps)


def sampling_variants(replay: ReplayBuffer, batch_size: int, rng, reps: int) -> dict:
    """Gathering a batch of frames: fancy indexing (what sample() does) vs np.take into reused buffers."""
    idx = lambda: replay._uniform_slots(batch_size, rng)  # noqa: E731
    buf = np.empty((2 * batch_size, 84, 84), np.uint8)

    def fancy():
        i = idx()
        return replay.frames[i], replay.frames[(i + replay.n_steps[i]) % replay.capacity]

    def take_into_buffer():
        i = idx()
        np.take(replay.frames, i, axis=0, out=buf[:batch_size])
        np.take(replay.frames, (i + replay.n_steps[i]) % replay.capacity, axis=0, out=buf[batch_size:])
        return buf

    return interleaved({
        "replay.sample() (whole Batch, fancy indexing)  [default]": lambda: replay.sample(batch_size, rng),
        "frames only, fancy indexing": fancy,
        "frames only, np.take into a reused (2B,84,84) buffer": take_into_buffer,
    }, 200, reps)


def replay_ops(reps: int) -> dict:
    """add_segment (one 20-step episode) and sample(32) on small and large buffers: cost must not grow
    with the size (uniform: O(1); prioritized: O(log n) sum-tree)."""
    rng = np.random.default_rng(0)
    t = SEGMENT_STEPS
    seg = Segment(frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8), actions=rng.integers(0, 8, t),
                  rewards=np.full(t, -0.05, np.float32), terminated=np.eye(1, t, t - 1, dtype=bool)[0],
                  truncated=np.zeros(t, bool))
    fns = {}
    for size in (5_000, 50_000):
        for prioritized in (False, True):
            rb = ReplayBuffer(size, prioritized=prioritized, n_step=3)
            while rb.slots_written < size + 100:
                rb.add_segment(seg)
            kind = "prioritized" if prioritized else "uniform"
            fns[f"add_segment, {kind}, {size} slots"] = lambda rb=rb: rb.add_segment(seg)
            fns[f"sample(32), {kind}, {size} slots"] = lambda rb=rb: rb.sample(32, rng)
    return interleaved(fns, 100, reps)


def acting_variants(cfg, reps: int) -> dict:
    learner = DQNLearner(cfg)
    obs = np.zeros((1, 84, 84), np.uint8)
    x = torch.from_numpy(obs)

    def no_grad():
        with torch.no_grad():
            return learner.online(x).argmax(1)

    return interleaved({
        "learner.act (inference_mode)  [default]": lambda: learner.act(obs),
        "torch.no_grad": no_grad,
        "grad enabled": lambda: learner.online(x).argmax(1),
    }, 50, reps)


def compiled(cfg, replay, rng, chunk, reps) -> tuple[dict, float]:
    learner = DQNLearner(cfg)
    learner.online = torch.compile(learner.online)
    learner.target = torch.compile(learner.target)
    resident = resident_batch(learner, cfg.batch_size, rng)
    t0 = time.perf_counter()
    learner.update_tensors(*resident)
    compile_s = time.perf_counter() - t0
    sample_rng = np.random.default_rng(1)
    return interleaved({
        "full": lambda: learner.update(replay.sample(cfg.batch_size, sample_rng)),
        "raw": lambda: learner.update_tensors(*resident),
    }, chunk, reps), compile_s


def row(threads: int, name: str, t: dict, note: str = "") -> None:
    (fw, fc), (rw, rc) = t["full"], t["raw"]
    print(f"{threads:>7}  {name:<24} {1 / fw:8.1f} {1 / rw:8.1f} {rw / fw:6.2f}   "
          f"{1 / fc:8.1f} {1 / rc:8.1f} {rc / fc:6.2f}  {note}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--replay-size", type=int, default=DQNConfig.replay_size)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=0, help="timed chunks per variant (default 5, --quick 3)")
    ap.add_argument("--table-threads", type=int, default=DQNConfig.torch_threads)
    args = ap.parse_args()
    chunk, reps = (5, 3) if args.quick else (10, 5)
    reps = args.reps or reps
    rng = np.random.default_rng(0)
    cfg = DQNConfig(replay_size=args.replay_size)
    print(f"load average at start: {os.getloadavg()[0]:.1f} (other users of the machine)")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads available, batch {cfg.batch_size}, "
          f"replay {cfg.replay_size} slots, target sync every {cfg.target_update_period} updates")
    t0 = time.perf_counter()
    replay = filled_replay(cfg, rng)
    print(f"replay filled in {time.perf_counter() - t0:.1f} s: {len(replay)} transitions, "
          f"{replay.nbytes / 2**20:.0f} MiB\n")

    print("(a) full step vs (b) raw peak, updates/s (median of interleaved chunks); (c) = a / b")
    print(f"{'':>7}  {'':<24} {'--- per wall second ---':>24}   {'--- per CPU second ---':>24}")
    print(f"{'threads':>7}  {'variant':<24} {'(a) full':>8} {'(b) raw':>8} {'(c)':>6}   "
          f"{'(a) full':>8} {'(b) raw':>8} {'(c)':>6}")
    for threads in args.threads:
        torch.set_num_threads(threads)
        variants = {"torch defaults": {"channels_last": False}, "channels_last [default]": {},
                    "channels_last+fused Adam": {"fused": True}}
        for name, v in variants.items():
            row(threads, name, full_vs_raw(cfg, replay, rng, chunk, reps, **v))
        if args.compile:
            try:
                t, cs = compiled(cfg, replay, rng, chunk, reps)
                row(threads, "torch.compile", t, f"(first call {cs:.0f} s)")
            except Exception as e:  # compile needs a working C++ toolchain; report, don't die
                print(f"{threads:>7}  torch.compile failed: {type(e).__name__}: {str(e)[:120]}")
    torch.set_num_threads(args.table_threads)

    print(f"\nthe tables below use {torch.get_num_threads()} thread(s) (--table-threads)")
    print("\nuint8 -> float32 placement, online forward+backward+Adam, ms/step (wall, CPU)")
    for name, (w, c) in conversion_variants(cfg, rng, chunk, reps).items():
        print(f"  {name:<56} {w * 1e3:8.2f} {c * 1e3:8.2f}")
    print("\nbatch gathering, ms/batch of 32 (obs + next_obs) (wall, CPU)")
    for name, (w, c) in sampling_variants(replay, cfg.batch_size, rng, reps).items():
        print(f"  {name:<56} {w * 1e3:8.3f} {c * 1e3:8.3f}")
    print("\nreplay operations, ms/call (wall, CPU), n_step=3")
    for name, (w, c) in replay_ops(reps).items():
        print(f"  {name:<56} {w * 1e3:8.3f} {c * 1e3:8.3f}")
    print("\nacting, one frame, ms/action (wall, CPU)")
    for name, (w, c) in acting_variants(cfg, reps).items():
        print(f"  {name:<56} {w * 1e3:8.3f} {c * 1e3:8.3f}")
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
