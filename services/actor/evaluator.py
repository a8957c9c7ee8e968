"""The evaluator: a greedy actor on the held-out starts that runs the paper's protocol (section 4.1).

It watches the weights and, each time the version passes a multiple of `eval_every` (5000 updates in the
paper), runs 100 greedy episodes from held-out starts of a capture (where the BFS oracle knows the optimum)
and publishes an EvalResult with the Fig 7 probe Q-values. With `best_dir` (facefind up gives it
RUN/checkpoint/best, where facefind train keeps its own) it also writes the weights of the best evaluation
so far (success, then fewer steps) there: the curves are not monotone, and those are the ones to deploy
(`--weights RUN/checkpoint/best`). A restarted evaluator keeps a better best it finds there.

Its log: one line per evaluation as soon as it is done (iteration, success, steps, reward, gap, persons),
and while it waits, a line every `progress_every` seconds naming the update it waits for.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import torch

from facefind_common.rl import checkpoint as ckpt
from facefind_common.rl.evaluate import evaluate, probe_start_ids, probe_states
from facefind_common.runtime.actor import Policy
from facefind_common.transport import bus, wire
from facefind_common.utils.progress import DEFAULT_EVERY_S, ProgressLine


class Evaluator:
    def __init__(self, session, rig: str, env, *, eval_every: int = 5000, episodes: int = 100,
                 component: str = "evaluator", seed: int = 1234, persons: str | None = None,
                 held_out: bool = False, best_dir: Path | None = None, variants: str | None = None,
                 progress_every: float = DEFAULT_EVERY_S, device: str = "cpu"):
        torch.set_num_threads(1)
        self.rig, self.env, self.eval_every, self.episodes, self.seed = rig, env, eval_every, episodes, seed
        self.policy = Policy(device)
        self.counter = wire.DecodeCounter()
        self.weights = bus.WeightsSubscriber(session, rig, counter=self.counter)
        self.pub_eval = bus.declare_publisher(session, bus.eval_key(rig))
        self.pub_stats = bus.declare_publisher(session, bus.stats_key(rig, component))
        self.token = bus.declare_alive(session, rig, component)
        self.session = session
        self.component = component
        self.persons, self.held_out = persons, held_out  # labels for the report's held-out-person result
        self.variants = variants  # the capture variant(s) evaluated on (the paper's PTZ test images: 1)
        self.probes = probe_start_ids(env)
        self.probe_obs = probe_states(env, self.probes)
        self.next_milestone = 0  # evaluate the first weights seen at or past each multiple of eval_every
        self.results: list[wire.EvalResult] = []
        self.best_dir = best_dir
        self.best = None
        try:
            self.best = ckpt.best_key(best_dir) if best_dir is not None else None
        except ckpt.CheckpointError as e:  # unreadable: the next evaluation's weights replace it
            print(f"{component}: ignoring the best weights kept in {best_dir}: {e}", flush=True)
        self.progress = ProgressLine(component, progress_every)
        self.stop = threading.Event()

    def evaluate_now(self) -> wire.EvalResult:
        res = evaluate(self.env, self.policy.act, episodes=self.episodes, iteration=self.policy.version,
                       seed=self.seed)
        with_q = self.policy.q_values(self.probe_obs)
        msg = res.message(with_q, evaluator=self.component, persons=self.persons, held_out=self.held_out,
                          variants=self.variants)
        self.keep_if_best(res)  # before the result goes out: whoever sees it finds the weights already kept
        self.pub_eval.put(msg.encode())
        self.pub_stats.put(wire.Stats(component=self.component, values={
            "iteration": res.iteration, "success_rate": res.success_rate, "avg_steps": res.avg_steps,
            "avg_reward": res.avg_reward, "oracle_steps": res.oracle_steps or float("nan"),
            "gap": res.gap or float("nan")}).encode())
        self.results.append(msg)
        # Printed whatever --progress-every says: an evaluation is the one figure a user watches for.
        self.progress.emit(iteration=res.iteration, success=float(res.success_rate), steps=float(res.avg_steps),
                           reward=float(res.avg_reward), gap=float("nan") if res.gap is None else float(res.gap),
                           persons=self.persons or "-", **({"held_out": "yes"} if self.held_out else {}))
        return msg

    def idle_line(self) -> dict:
        """The periodic line's figures while no new evaluation is due."""
        version = self.policy.version
        return {"waiting for update": self.next_milestone,
                "weights": "none" if version == wire.NO_WEIGHTS else version, "evaluations": len(self.results)}

    def keep_if_best(self, res) -> None:
        kept = {"updates": self.policy.version, "success_rate": res.success_rate, "avg_steps": res.avg_steps,
                "avg_reward": res.avg_reward, "gap": res.gap}
        key = ckpt.eval_key(kept)
        if self.best_dir is None or not math.isfinite(sum(key)) or (self.best is not None and key <= self.best):
            return
        try:
            ckpt.save_online(self.best_dir, self.policy.net, self.policy.version,
                             {"eval": kept, "run": self.policy.run})
            self.best = key
        except OSError as e:  # a full or read-only disk must not stop the evaluations
            print(f"{self.component}: could not keep the best weights in {self.best_dir}: {e}", flush=True)

    def run(self) -> None:
        while not self.stop.wait(0.05):
            if self.progress.due():
                self.progress.emit(**self.idle_line())
            new = self.weights.poll() or self.weights.offer(
                bus.fetch_latest_weights(self.session, self.rig, timeout=0.5, counter=self.counter)
                if self.policy.version == wire.NO_WEIGHTS else None)
            if new is None or not self.policy.load(new):
                continue
            if self.policy.version >= self.next_milestone:
                self.evaluate_now()
                self.next_milestone = (self.policy.version // self.eval_every + 1) * self.eval_every

    def close(self) -> None:
        self.weights.close()
        self.pub_eval.undeclare()
        self.pub_stats.undeclare()
        self.token.undeclare()
