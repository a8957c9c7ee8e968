"""Peer benchmark: Stable-Baselines3 DQN against `facefind train` on facefind/PtzReplay-v0 (person 0).

Both run at once, side by side, each pinned to its own core (taskset) with one torch thread, on the same
capture, seeds, hyperparameters and network, and both are evaluated with the project's protocol
(facefind_common.rl.evaluate.evaluate: 100 greedy episodes from the held-out starts, seed 1234) every 1000
updates until success >= 0.9. Printed: each side's updates, wall and CPU seconds to that level, and the
ratio SB3 / facefind. CPU seconds are the figure that holds on a shared machine; the load average is
printed beside them.

The same experiment on both sides:
- network: the paper's (conv 32 8x8 s4, 64 4x4 s2, 64 3x3 s1, FC 256, FC 8): SB3's NatureCNN with
  features_dim=256 and net_arch=[] is exactly that; frames scaled by 1/255 inside on both sides;
- DQNConfig's defaults on both: Adam lr 2.5e-4 eps 1.5e-4, batch 32, one update per env step after 2000,
  gamma 0.9, target copied every 250 updates, replay 50k, epsilon 1 -> 0.05 over 12k env steps, gradient
  norm clipped at 10, squared TD error: SB3's Huber loss is swapped for the mean squared error
  (`--sb3-loss huber` keeps SB3's own and sets facefind's loss=huber instead);
- not the same: SB3's DQN has no double-DQN target and no bf16, both facefind defaults
  (`--facefind-set double_dqn=false --facefind-set bf16=false` compares plain fp32 DQN with plain);
- truncation at 20 steps bootstraps on both (SB3: handle_timeout_termination).
Optional dependency: `.venv/bin/pip install stable-baselines3` (the `bench` extra in pyproject.toml).

    .venv/bin/python bench/peer.py --seeds 0            # both sides, seed 0 (~5-10 min on a shared box)
    .venv/bin/python bench/peer.py --seeds 0 1 --out runs/peer
    # the batch flags go to both sides with --set:
    .venv/bin/python bench/peer.py --seeds 0 \
        --set batch_size=256 --set update_every=8 --set target_update_period=62 --set lr=7e-4

--set KEY=VALUE (DQNConfig fields) changes the experiment on both sides; --facefind-set only facefind's
(what SB3 has no counterpart for: double_dqn, bf16, fused_adam, channels_last). Evaluations come every
32,000 samples on both sides (1000 updates at batch 32, 125 at batch 256), so both are looked at after the
same amount of learning.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

EVAL_SAMPLES = 32_000  # an evaluation every 1000 updates at batch 32
EVAL_EPISODES, EVAL_SEED = 100, 1234  # facefind train's make_eval_fn


def sb3_side(dataset: str, seed: int, total_env_steps: int, threshold: float, loss: str, out: Path,
             overrides: list[str]) -> dict:
    """One SB3 run in this process; evaluations as {updates, success_rate, avg_steps, wall_s, cpu_s}."""
    import gymnasium as gym
    import numpy as np
    import torch
    import torch.nn.functional as F
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    import facefind_common.envs.env  # noqa: F401  (registers facefind/PtzReplay-v0)
    from facefind_common.envs.env import make_replay_env
    from facefind_common.rl.dqn import DQNConfig
    from facefind_common.rl.evaluate import evaluate

    if loss == "mse":  # the paper's squared TD error, as facefind's default (SB3 hard-codes Huber)
        import stable_baselines3.dqn.dqn as sb3_dqn

        class _MSE:
            smooth_l1_loss = staticmethod(F.mse_loss)

        sb3_dqn.F = _MSE
    torch.set_num_threads(1)
    from facefind_common.rl.train import parse_overrides

    cfg = DQNConfig(**parse_overrides(overrides))
    every = EVAL_SAMPLES // cfg.batch_size
    env = gym.make("facefind/PtzReplay-v0", dataset=dataset, persons=[0])
    eval_env = make_replay_env(dataset, persons=[0])
    model = DQN(
        "CnnPolicy", env, learning_rate=cfg.lr, buffer_size=cfg.replay_size, learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size, gamma=cfg.gamma, train_freq=cfg.update_every, gradient_steps=1,
        target_update_interval=cfg.target_update_period * cfg.update_every, tau=1.0,
        exploration_initial_eps=cfg.eps_start, exploration_final_eps=cfg.eps_end,
        exploration_fraction=cfg.eps_decay_steps / total_env_steps, max_grad_norm=cfg.max_grad_norm,
        replay_buffer_kwargs={"handle_timeout_termination": True}, seed=seed, device="cpu", verbose=0,
        policy_kwargs={"features_extractor_kwargs": {"features_dim": 256}, "net_arch": [],
                       "optimizer_kwargs": {"eps": cfg.adam_eps}, "normalize_images": True},
    )
    n_params = sum(p.numel() for p in model.q_net.parameters())
    evals: list[dict] = []

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    class EvalEvery(BaseCallback):
        def _on_training_start(self) -> None:
            self.t0, self.c0, self.last = time.perf_counter(), time.process_time(), 0

        def _on_step(self) -> bool:
            u = model._n_updates
            if u >= self.last + every:
                self.last = u - u % every
                res = evaluate(eval_env, act, episodes=EVAL_EPISODES, iteration=u, seed=EVAL_SEED)
                evals.append({"updates": u, "success_rate": res.success_rate, "avg_steps": res.avg_steps,
                              "wall_s": time.perf_counter() - self.t0, "cpu_s": time.process_time() - self.c0})
                print(f"sb3 seed {seed}: {evals[-1]}", flush=True)
                return res.success_rate < threshold
            return True

    model.learn(total_timesteps=total_env_steps, callback=EvalEvery())
    result = {"side": "sb3", "seed": seed, "params": n_params, "evals": evals}
    (out / f"sb3-s{seed}.json").write_text(json.dumps(result, indent=1))
    return result


def facefind_cmd(dataset: str, seed: int, total_env_steps: int, threshold: float, loss: str, run_dir: Path,
                 overrides: list[str]):
    from facefind_common.rl.train import parse_overrides

    every = EVAL_SAMPLES // parse_overrides(overrides).get("batch_size", 32)
    return [sys.executable, "-c", "from facefind_common.cli import main; raise SystemExit(main())", "train",
            "--rig", "ptz", "--persons", "0", "--dataset", dataset, "--until-success", str(threshold),
            "--total-env-steps", str(total_env_steps), "--run-dir", str(run_dir), "--set", f"seed={seed}",
            "--set", f"eval_every_updates={every}", "--set", "torch_threads=1", "--set", f"loss={loss}",
            *[x for o in overrides for x in ("--set", o)]]


def facefind_evals(run_dir: Path) -> list[dict]:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return [{"updates": r.get("updates", r.get("iteration")), "success_rate": r["success_rate"],
             "avg_steps": r["avg_steps"], "wall_s": r["wall_s"], "cpu_s": r.get("cpu_s")}
            for r in rows if r.get("kind") == "eval"]


def first_hit(evals: list[dict], threshold: float) -> dict | None:
    return next((e for e in evals if e["success_rate"] >= threshold), None)


def pinned(cmd: list[str], core: int) -> list[str]:
    from shutil import which

    return ["taskset", "-c", str(core), *cmd] if which("taskset") and (os.cpu_count() or 1) > core else cmd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--dataset", default=None, help="ptz person-0 capture (default: rendered on first use)")
    ap.add_argument("--total-env-steps", type=int, default=14_000)
    ap.add_argument("--threshold", type=float, default=0.9)
    ap.add_argument("--sb3-loss", choices=["mse", "huber"], default="mse")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "peer")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a DQNConfig override for both sides (the experiment: batch, lr, periods)")
    ap.add_argument("--facefind-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a DQNConfig override for facefind only (double_dqn, bf16, fused_adam: no SB3 counterpart)")
    ap.add_argument("--sb3-only", action="store_true", help=argparse.SUPPRESS)  # the pinned child process
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.dataset is None:
        from facefind_common.rl.train import default_capture

        args.dataset = str(default_capture("ptz", (0,)))
    if args.sb3_only:
        for seed in args.seeds:
            sb3_side(args.dataset, seed, args.total_env_steps, args.threshold, args.sb3_loss, args.out, args.set)
        return

    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    rows = []
    for seed in args.seeds:
        load0 = os.getloadavg()
        run_dir = args.out / f"facefind-s{seed}"
        if run_dir.exists():
            import shutil

            shutil.rmtree(run_dir)
        sb3 = subprocess.Popen(pinned([sys.executable, __file__, "--sb3-only", "--seeds", str(seed), "--dataset",
                                       args.dataset, "--total-env-steps", str(args.total_env_steps),
                                       "--threshold", str(args.threshold), "--sb3-loss", args.sb3_loss,
                                       "--out", str(args.out), *[x for o in args.set for x in ("--set", o)]], 0),
                               cwd=ROOT, env=env)
        ff = subprocess.Popen(pinned(facefind_cmd(args.dataset, seed, args.total_env_steps, args.threshold,
                                                  args.sb3_loss, run_dir, args.set + args.facefind_set), 1),
                              cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if ff.wait() != 0 or sb3.wait() != 0:
            raise SystemExit(f"seed {seed}: a side failed (facefind {ff.returncode}, sb3 {sb3.returncode})")
        load1 = os.getloadavg()
        sides = {"sb3": json.loads((args.out / f"sb3-s{seed}.json").read_text())["evals"],
                 "facefind": facefind_evals(run_dir)}
        rows.append({"seed": seed, "load_start": load0[0], "load_end": load1[0],
                     **{k: first_hit(v, args.threshold) for k, v in sides.items()}, "curves": sides})
    (args.out / "peer.json").write_text(json.dumps({"set": args.set, "facefind_set": args.facefind_set,
                                                    "rows": rows}, indent=1))

    print(f"\ntime to success >= {args.threshold} on facefind/PtzReplay-v0 (person 0), one core each, "
          f"loss {args.sb3_loss} on both, evaluation every {EVAL_SAMPLES} samples; both: {args.set or 'defaults'}; "
          f"facefind only: {args.facefind_set or 'nothing'}")
    print("| seed | side | updates | success | wall s | CPU s | load avg start-end |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        for side in ("sb3", "facefind"):
            h = r[side]
            if h is None:
                print(f"| {r['seed']} | {side} | not reached | - | - | - | {r['load_start']:.1f}-{r['load_end']:.1f} |")
            else:
                print(f"| {r['seed']} | {side} | {h['updates']} | {h['success_rate']:.2f} | {h['wall_s']:.0f} | "
                      f"{h['cpu_s']:.0f} | {r['load_start']:.1f}-{r['load_end']:.1f} |")
        if r["sb3"] and r["facefind"]:
            a, b = r["sb3"], r["facefind"]
            print(f"| {r['seed']} | ratio sb3 / facefind | {a['updates'] / b['updates']:.2f} | | "
                  f"{a['wall_s'] / b['wall_s']:.2f} | {a['cpu_s'] / b['cpu_s']:.2f} | |")


if __name__ == "__main__":
    main()
