"""How long a checkpoint stalls the learner's update loop: synchronous save vs the background writer.

    .venv/bin/python bench/checkpoint_stall.py [--repeats 9] [--torch-threads 1]

sync        ckpt.save on the update loop's thread (what the learner did before; still its save on SIGTERM)
background  ckpt.snapshot (tensor copies) on the loop's thread, the write (SHA-256, safetensors, fsync,
            rename) on BackgroundWriter's thread; the loop goes on updating meanwhile, so the figure that
            matters is the loop's extra time: snapshot plus how much slower the updates run during the write.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facefind_common.rl import checkpoint as ckpt  # noqa: E402
from facefind_common.rl.dqn import DQNConfig, DQNLearner  # noqa: E402
from facefind_common.rl.replay_memory import Batch  # noqa: E402


def batch(n: int, seed: int) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(obs=rng.integers(0, 256, (n, 84, 84), dtype=np.uint8), actions=rng.integers(0, 8, n),
                 rewards=rng.standard_normal(n).astype(np.float32),
                 next_obs=rng.integers(0, 256, (n, 84, 84), dtype=np.uint8),
                 terminated=rng.random(n) < 0.1, truncated=np.zeros(n, bool), n_steps=np.ones(n, np.int64),
                 indices=np.arange(n), stamps=np.arange(n), is_weights=np.ones(n, np.float32),
                 weights_version=np.zeros(n, np.int64))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--torch-threads", type=int, default=1)
    args = p.parse_args()
    cfg = DQNConfig(torch_threads=args.torch_threads)
    torch.set_num_threads(cfg.torch_threads)
    learner = DQNLearner(cfg)
    b = batch(cfg.batch_size, 0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        learner.update(b)  # warm-up, and Adam's state exists
    update_ms = []
    for _ in range(30):
        t = time.perf_counter()
        learner.update(b)
        update_ms.append(1e3 * (time.perf_counter() - t))
    base = statistics.median(update_ms)
    with tempfile.TemporaryDirectory() as d:
        sync_ms = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            ckpt.save(d, learner, cfg.to_dict(), {}, rng)
            sync_ms.append(1e3 * (time.perf_counter() - t))
        size_mb = os.path.getsize(ckpt.checkpoint_path(d)) / 1e6
        writer = ckpt.BackgroundWriter(d)
        snap_ms, extra_ms, during = [], [], []
        for _ in range(args.repeats):
            local = []  # the update time just before (the machine's load drifts)
            for _ in range(10):
                t = time.perf_counter()
                learner.update(b)
                local.append(1e3 * (time.perf_counter() - t))
            t = time.perf_counter()
            writer.submit(*ckpt.snapshot(learner, cfg.to_dict(), {}, rng))
            snap_ms.append(1e3 * (time.perf_counter() - t))
            n, t_loop = 0, time.perf_counter()
            while writer.busy:  # the update loop goes on while the file is written
                t = time.perf_counter()
                learner.update(b)
                during.append(1e3 * (time.perf_counter() - t))
                n += 1
            loop = 1e3 * (time.perf_counter() - t_loop)
            extra_ms.append(snap_ms[-1] + max(0.0, loop - n * statistics.median(local)))
        assert writer.written == args.repeats and writer.error is None
    load = os.getloadavg()[0]
    print(f"checkpoint {size_mb:.1f} MB, update {base:.1f} ms (median), torch threads {cfg.torch_threads}, "
          f"load average {load:.2f}")
    print(f"sync save:            loop stalled {statistics.median(sync_ms):7.1f} ms median, {max(sync_ms):7.1f} max")
    print(f"background snapshot:  loop stalled {statistics.median(snap_ms):7.1f} ms median, {max(snap_ms):7.1f} max")
    print(f"background, all told: loop lost    {statistics.median(extra_ms):7.1f} ms median, {max(extra_ms):7.1f} max"
          f"  (snapshot + slower updates during the write; updates during it: median "
          f"{statistics.median(during) if during else float('nan'):.1f} ms)")


if __name__ == "__main__":
    main()
