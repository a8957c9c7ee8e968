"""Replay-env steps/s through the Gymnasium API on one core (goal >= 100k/s).

    python bench/replay_env.py [CAPTURE.mcap] [--steps 300000]

Without a capture it uses a synthetic full arm grid (21x5x65) with the same array layout.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

from facefind_common.core.grid import arm_grid
from facefind_common.envs import dataset as ds
from facefind_common.envs.env import make_replay_env


def synthetic_arm_capture() -> ds.CaptureData:
    g = arm_grid()
    n = g.size
    rng = np.random.default_rng(0)
    idx = np.indices(g.shape).reshape(3, -1).T
    d = np.hypot(idx[:, 0] - 10, (idx[:, 2] - 44) / 2)
    ratio = np.where(d < 8, 0.02 * d, np.nan).astype(np.float32)
    meta = {"rig": "arm", "grid": g.to_dict(), "scenes": [{"person": 0, "variant": 0}]}
    return ds.CaptureData(meta, rng.integers(0, 255, (1, n, 84, 84), dtype=np.uint8), ratio[None],
                          np.zeros((1, n, 4), np.int32), np.ones((1, n), np.int64))


def run(env, steps: int) -> float:
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 8, steps).tolist()
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("dataset", nargs="?")
    p.add_argument("--steps", type=int, default=300_000)
    a = p.parse_args()
    data = ds.load(a.dataset) if a.dataset else synthetic_arm_capture()
    direct = make_replay_env(data)
    wrapped = gym.make("facefind/ArmReplay-v0" if data.meta["rig"] == "arm" else "facefind/PtzReplay-v0",
                       dataset=data)
    src = a.dataset or "synthetic 21x5x65 arm grid"
    print(f"replay env on {src}, {a.steps} random-action steps (resets included), one core")
    print(f"  env.step (FaceFindEnv)            {run(direct, a.steps):>10,.0f} steps/s")
    print(f"  gym.make(...).step (with wrappers) {run(wrapped, a.steps):>10,.0f} steps/s")


if __name__ == "__main__":
    main()
