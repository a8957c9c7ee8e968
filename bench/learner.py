"""Learner throughput against the machine: the update's FLOPs, achieved GFLOP/s, the matmul peaks, speed flags.

First the machine: fp32 and bf16 matmul peaks (2048x2048, one thread; the GPU's too when torch.cuda is
available), and the update's FLOPs counted from the network's conv/linear MACs (forward on s' through the
target net, forward on s through the online net, backward ~2x the online forward; a double-DQN forward more).

Then each speed flag (DQNConfig fields: bf16, channels_last, compile, batch_size/update_every, torch_threads):
(a) full step: sample from a filled replay, numpy -> torch, forward, backward, Adam step, periodic target
    sync (DQNLearner.update, the function both the single-process loop and the distributed learner call);
(b) raw peak: DQNLearner.update_tensors on resident tensors (no replay, no conversion);
(c) a / b: how much of the step the replay sampler and the conversion cost.
Each row gives updates/s, samples/s (updates/s x batch: what learning speed depends on at a fixed replay
ratio), achieved GFLOP/s and its share of the fp32 and bf16 peaks, and samples/s against today's default.
Then the smaller variants: where uint8 -> float happens, how the replay gathers a batch, and
which grad mode acting uses (--all).

Timings interleave the variants in short chunks and take the median chunk, so drift from other users of the
machine hits all alike. Each figure is given per wall-clock second and per CPU second of this process
(time.process_time). On a machine shared with other jobs the wall figure swings by 2-5x between runs; with
one thread the CPU figure does not (it excludes time spent waiting for a core), so decisions between
variants use it. With two threads the CPU figure counts both threads, so there only wall counts.

    .venv/bin/python bench/learner.py            # machine peaks + speed flags (~2 min on 2 cores)
    .venv/bin/python bench/learner.py --quick    # fewer repetitions
    .venv/bin/python bench/learner.py --compile  # also torch.compile (adds compilation, timed)
    .venv/bin/python bench/learner.py --all      # also the smaller variants (conversion, conv stack, gathering, acting)
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facefind_common.rl.dqn import DQNConfig, DQNLearner, make_replay  # noqa: E402
from facefind_common.rl.network import QNetwork  # noqa: E402
from facefind_common.rl.replay_memory import ReplayBuffer, Segment  # noqa: E402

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


# ---- the machine and the update's arithmetic ---------------------------------------------------------------

def forward_macs(net: torch.nn.Module) -> int:
    """Multiply-accumulates of one frame's forward pass, summed over the conv and linear layers."""
    macs = [0]

    def hook(m, _inp, out):
        per_out = (m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
                   if isinstance(m, torch.nn.Conv2d) else m.in_features)
        macs[0] += out[0].numel() * per_out  # out[0]: one frame

    hooks = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    try:
        with torch.no_grad():
            net(torch.zeros(1, 84, 84, dtype=torch.uint8, device=next(net.parameters()).device))
    finally:
        for h in hooks:
            h.remove()
    return macs[0]


def update_flops(cfg: DQNConfig) -> float:
    """FLOPs of one update: target forward on s', online forward on s, backward ~2x that forward (input and
    weight gradients), plus the online forward on s' for double DQN. 1 MAC = 2 FLOPs."""
    fwd = 2 * forward_macs(QNetwork(cfg.n_actions, cfg.dueling))
    passes = 1 + 1 + 2 + (1 if cfg.double_dqn else 0)
    return float(fwd * passes * cfg.batch_size)


def matmul_peak(dtype: torch.dtype, device: str = "cpu", n: int = 2048, seconds: float = 1.5) -> tuple[float, float]:
    """(GFLOP/s per wall second, per CPU second) of an n x n matmul in `dtype` on the current threads."""
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(2):
        a @ b
    sync()
    walls, cpus = [], []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(walls) < 3:
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(4):
            a @ b
        sync()
        walls.append((time.perf_counter() - w0) / 4)
        cpus.append((time.process_time() - c0) / 4)
    flops = 2.0 * n**3
    # the best chunk: a peak is what the core can do, other users of the machine only take from it
    return flops / min(walls) / 1e9, flops / max(min(cpus), 1e-9) / 1e9


# ---- speed flags ----------------------------------------------------------------------------------------------

def speed_flags(args) -> dict[str, dict]:
    """name -> DQNConfig overrides. batch 128 every 4 env steps keeps 32 samples per
    env step (the replay ratio) with a quarter of the updates. The first row is the baseline of "x today":
    fp32 with foreach Adam, the default before issue 15 (its 42 updates/s)."""
    plain = {"double_dqn": False}  # the paper's DQN target: 4 forward passes' worth per update
    flags = {
        "fp32 foreach Adam [issue baseline]": {**plain, "bf16": False, "fused_adam": False},
        "fp32 fused Adam": {**plain, "bf16": False},
        "fp32 contiguous (no channels_last)": {**plain, "bf16": False, "channels_last": False},
        "bf16 (features_16bit; FC fp32)": {**plain, "bf16": True},
        "default: double DQN, bf16=auto": {},
        "fp32 batch 128 / 4 steps": {**plain, "bf16": False, "batch_size": 128, "update_every": 4},
        "bf16 batch 64 / 2 steps": {**plain, "bf16": True, "batch_size": 64, "update_every": 2},
        "bf16 batch 128 / 4 steps": {**plain, "bf16": True, "batch_size": 128, "update_every": 4},
        "bf16 batch 256 / 8 steps": {**plain, "bf16": True, "batch_size": 256, "update_every": 8},
        "double DQN, bf16, batch 64 / 2 steps": {"bf16": True, "batch_size": 64, "update_every": 2},
        "double DQN, bf16, batch 128 / 4 steps": {"bf16": True, "batch_size": 128, "update_every": 4},
        "double DQN, bf16, batch 256 / 8 steps": {"bf16": True, "batch_size": 256, "update_every": 8},
    }
    if args.compile:
        flags["compile fp32"] = {**plain, "compile": True, "bf16": False}
        flags["compile bf16"] = {**plain, "compile": True, "bf16": True}
        flags["compile bf16 batch 128 / 4"] = {**plain, "compile": True, "bf16": True, "batch_size": 128,
                                                "update_every": 4}
    return flags


def time_flags(flags, base: DQNConfig, replay, rng, chunk_s: float, reps: int) -> dict:
    """{name: (cfg, {"full": (wall, cpu), "raw": (wall, cpu)}, compile_s)} per update, interleaved chunks."""
    fns, cfgs, compile_s = {}, {}, {}
    for name, over in flags.items():
        cfg = dataclasses.replace(base, **over)
        learner = DQNLearner(cfg)
        sample_rng = np.random.default_rng(1)
        resident = resident_batch(learner, cfg.batch_size, rng)
        t0 = time.perf_counter()
        learner.update_tensors(*resident)  # the first call: compiles when cfg.compile
        compile_s[name] = time.perf_counter() - t0
        # chunks of about the same work whatever the batch: 32 samples x `chunk` per chunk
        n = max(1, round(chunk_s * 32 / cfg.batch_size))
        fns[(name, "full")] = (lambda lr=learner, c=cfg, r=sample_rng: lr.update(replay.sample(c.batch_size, r)), n)
        fns[(name, "raw")] = (lambda lr=learner, t=resident: lr.update_tensors(*t), n)
        cfgs[name] = cfg
    timed = interleaved_n(fns, reps)
    return {name: (cfgs[name], {"full": timed[(name, "full")], "raw": timed[(name, "raw")]}, compile_s[name])
            for name in flags}


def interleaved_n(fns: dict, reps: int) -> dict:
    """Like interleaved() with a chunk length per fn: {key: (fn, n)} -> {key: (wall s, cpu s) per call}."""
    for fn, _ in fns.values():
        for _ in range(2):
            fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(reps):
        for k, (fn, n) in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(n):
                fn()
            wall[k].append((time.perf_counter() - w0) / n)
            cpu[k].append((time.process_time() - c0) / n)
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in fns}


def print_flag_table(threads: int, results: dict, peaks: dict) -> None:
    base_cfg, base_t, _ = next(iter(results.values()))
    base_sps = base_cfg.batch_size / base_t["full"][1]
    p32, p16 = peaks["fp32"][1], peaks["bf16"][1]
    print(f"{'threads':>7}  {'flag':<40} {'upd/s':>7} {'upd/s':>7} {'(c)':>5} {'samples/s':>9} {'GFLOP/s':>8} "
          f"{'%fp32':>6} {'%bf16':>6} {'x today':>7}  {'first call':>10}")
    print(f"{'':>7}  {'':<40} {'wall':>7} {'CPU':>7} {'a/b':>5} {'CPU':>9} {'CPU':>8} {'peak':>6} {'peak':>6} "
          f"{'(CPU)':>7}")
    for name, (cfg, t, first) in results.items():
        (fw, fc), (_rw, rc) = t["full"], t["raw"]
        gflops = update_flops(cfg) / fc / 1e9
        sps = cfg.batch_size / fc
        print(f"{threads:>7}  {name:<40} {1 / fw:7.1f} {1 / fc:7.1f} {rc / fc:5.2f} {sps:9.0f} {gflops:8.1f} "
              f"{100 * gflops / p32:5.0f}% {100 * gflops / p16:5.0f}% {sps / base_sps:7.2f}  {first:9.2f}s")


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


def conv_stack_variants(rng, reps) -> dict:
    """The full bf16 update (double DQN) with the conv stack as QNetwork.features_16bit (what runs: conv 1 over
    4x4 blocks, ReLUs fused into oneDNN's convolutions) and as plain autocast convolutions with separate ReLUs,
    at batch 32, 128 and 256; both in the same process, interleaved."""
    fns = {}
    for batch in (32, 128, 256):
        for how in ("features_16bit [runs]", "autocast convolutions"):
            learner = DQNLearner(DQNConfig(bf16=True, batch_size=batch))
            if how != "features_16bit [runs]":
                for net in (learner.online, learner.target):  # QNetwork's forward without its 16-bit stack
                    net.forward = lambda obs, n=net: n.q_from_scaled(obs.reshape(-1, 1, 84, 84).float().mul_(1 / 255))
            resident = resident_batch(learner, batch, rng)
            fns[f"batch {batch}, {how}"] = (lambda lr=learner, t=resident: lr.update_tensors(*t),
                                            max(1, 320 // batch))
    return interleaved_n(fns, reps)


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--all", action="store_true", help="also the smaller variants (conversion, gathering, acting)")
    ap.add_argument("--replay-size", type=int, default=DQNConfig.replay_size)
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--only", nargs="+", default=None, help="flag names (substrings) to time; the first row is "
                    "always today's default")
    ap.add_argument("--reps", type=int, default=0, help="timed chunks per variant (default 5, --quick 3)")
    ap.add_argument("--table-threads", type=int, default=DQNConfig.torch_threads)
    args = ap.parse_args()
    chunk, reps = (5, 3) if args.quick else (10, 5)
    reps = args.reps or reps
    rng = np.random.default_rng(0)
    cfg = DQNConfig(replay_size=args.replay_size)
    print(f"load average at start: {' '.join(f'{x:.1f}' for x in os.getloadavg())} (1/5/15 min; other users)")
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, batch {cfg.batch_size}, replay {cfg.replay_size} "
          f"slots, target sync every {cfg.target_update_period} updates")

    torch.set_num_threads(1)
    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    print("\nmatmul peak, 2048x2048, 1 thread (best chunk), GFLOP/s per wall / per CPU second:")
    for k, (w, c) in peaks.items():
        print(f"  cpu {k}: {w:7.1f} {c:7.1f}")
    if torch.cuda.is_available():
        for k, dt in (("fp32", torch.float32), ("tf32", None), ("bf16", torch.bfloat16)):
            torch.backends.cuda.matmul.allow_tf32 = dt is None
            w, _ = matmul_peak(dt or torch.float32, "cuda", n=8192)
            print(f"  cuda {k} ({torch.cuda.get_device_name()}), 8192x8192: {w:9.1f} GFLOP/s")
        torch.backends.cuda.matmul.allow_tf32 = False
    macs = forward_macs(QNetwork())
    plain = dataclasses.replace(cfg, double_dqn=False)
    print(f"\nnetwork: {macs / 1e6:.2f} M MACs per frame forward; update at batch {cfg.batch_size}: "
          f"{update_flops(plain) / 1e9:.3f} GFLOP (fwd s' + fwd s + bwd 2x; 4 forward passes' worth), "
          f"{update_flops(dataclasses.replace(cfg, double_dqn=True)) / 1e9:.3f} with double DQN's fifth")

    t0 = time.perf_counter()
    replay = filled_replay(cfg, rng)
    print(f"replay filled in {time.perf_counter() - t0:.1f} s: {len(replay)} transitions, "
          f"{replay.nbytes / 2**20:.0f} MiB\n")

    flags = speed_flags(args)
    if args.only:
        first = next(iter(flags))
        flags = {k: v for k, v in flags.items() if k == first or any(o in k for o in args.only)}
    print("speed flags: (a) full step (replay sample + update), (b) raw update on resident tensors, (c) = b/a "
          "time share; samples/s = updates/s x batch; GFLOP/s and the peak shares per CPU second of (a)")
    for threads in args.threads:
        torch.set_num_threads(threads)
        try:
            results = time_flags(flags, cfg, replay, rng, chunk, reps)
        except Exception as e:  # compile needs a working C++ toolchain; report, don't die
            print(f"{threads:>7}  failed: {type(e).__name__}: {str(e)[:200]}")
            continue
        print_flag_table(threads, results, peaks)
    if threads != 1:
        print("(with several threads the CPU columns count every thread: compare the wall column)")
    torch.set_num_threads(args.table_threads)

    if args.all:
        print(f"\nthe tables below use {torch.get_num_threads()} thread(s) (--table-threads)")
        print("\nuint8 -> float32 placement, online forward+backward+Adam, ms/step (wall, CPU)")
        for name, (w, c) in conversion_variants(cfg, rng, chunk, reps).items():
            print(f"  {name:<56} {w * 1e3:8.2f} {c * 1e3:8.2f}")
        print("\nthe conv stack under bf16, full update, ms/update (wall, CPU)")
        for name, (w, c) in conv_stack_variants(rng, reps).items():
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
    print(f"\nload average at end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
