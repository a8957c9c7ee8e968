"""The paper's test protocol (section 4.1): greedy episodes from random held-out starts.

Every `eval_every` iterations (one iteration = one gradient update) run 100 greedy episodes and report
average steps, average reward (mean episode return), success rate and, where the env knows the BFS oracle,
the optimality gap on the same starts. Also the Q-values of actions 1 and 2 on the probe states of Fig 7.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from facefind_common.core import oracle
from facefind_common.transport import wire


@dataclass
class EvalRound:
    """One round of the protocol with its per-episode detail; `message()` is what goes on the bus (the one
    EvalResult: `facefind train` records and the distributed evaluator publishes the same)."""

    iteration: int
    episodes: int
    avg_steps: float
    avg_reward: float
    success_rate: float
    oracle_steps: float | None  # mean BFS steps on the same starts
    gap: float | None  # avg_steps / oracle_steps
    aborted: int = 0
    starts: list[int] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)

    def summary(self) -> dict:
        d = asdict(self)
        for k in ("starts", "steps", "successes"):
            d.pop(k)
        return d

    def message(self, q_values: np.ndarray | None = None, **labels) -> wire.EvalResult:
        """The wire.EvalResult of this round; `labels`: evaluator, persons, held_out, variants."""
        return wire.EvalResult(iteration=self.iteration, avg_steps=self.avg_steps, avg_reward=self.avg_reward,
                               success_rate=self.success_rate, n_episodes=self.episodes,
                               optimality_gap=self.gap if self.gap is not None else float("nan"),
                               q_values=None if q_values is None else np.asarray(q_values, np.float32), **labels)


def evaluate(env, act: Callable[[np.ndarray], np.ndarray], *, episodes: int = 100, iteration: int = 0,
             seed: int = 0, starts: np.ndarray | None = None) -> EvalRound:
    """Greedy episodes. `act` maps a batch of observations (B, ...) to actions (B,).

    Starts come from the env's held-out set ('eval' split) when it has one, else from reset(split='eval').
    All episodes run in lockstep so the network sees one batch per step instead of one state per call.
    """
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    if starts is None:
        try:
            pool = base.start_ids("eval")
        except NotImplementedError:
            pool = None
        if pool is not None:
            starts = rng.choice(pool, size=episodes, replace=len(pool) < episodes)
    n = episodes if starts is None else len(starts)
    obs, chosen = [], []
    envs = [env] + [clone_env(env) for _ in range(n - 1)]
    for i, e in enumerate(envs):
        if starts is not None:
            o, info = e.reset(options={"start": int(starts[i])})
        else:
            o, info = e.reset(seed=seed + i, options={"split": "eval"})
        obs.append(o)
        chosen.append(int(info.get("start_id", starts[i] if starts is not None else -1)))
    steps = np.zeros(n, np.int64)
    returns = np.zeros(n)
    success = np.zeros(n, bool)
    alive = np.ones(n, bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = act(np.stack([obs[i] for i in idx]))
        for i, a in zip(idx, actions, strict=True):
            o, r, term, trunc, info = envs[i].step(int(a))
            obs[i] = o
            steps[i] += 1
            returns[i] += r
            if term or trunc:
                alive[i] = False
                success[i] = bool(info["success"]) and not info["out_of_range"]
    oracle_steps = np.array([base.oracle_steps(s) for s in chosen])
    known = bool(np.all(oracle_steps > 0))
    mean_oracle = float(oracle_steps.mean()) if known else None
    return EvalRound(iteration, n, float(steps.mean()), float(returns.mean()), float(success.mean()),
                      mean_oracle, oracle.optimality_gap(steps, oracle_steps) if known else None,
                      starts=chosen, steps=steps.tolist(), successes=success.tolist())


def clone_env(env):
    """A second env over the same world (replay: shares the arrays; live: shares the render cache)."""
    from facefind_common.envs.env import FaceFindEnv

    base = env.unwrapped
    if isinstance(base, FaceFindEnv):
        return FaceFindEnv(base.world, max_steps=base.max_steps, tau=base.tau, channel_first=base.channel_first)
    return copy.deepcopy(base)  # small test envs


def probe_start_ids(env) -> np.ndarray:
    """Fig 7's probe states. Arm: the 21 poses y = -0.5..0.5 step 0.05 at z = 0.2, theta = 0 (scene 0).
    PTZ (our analogue): the 26 pan positions at the tilt row with the most detected faces."""
    base = env.unwrapped
    g = getattr(base, "grid", None)
    if g is None:  # a test env without a pose grid: its held-out starts
        return np.asarray(base.start_ids("eval"))[:21]
    if g.rig == "arm":
        z = int(round((0.2 - g.axes[1].start) / g.axes[1].step))
        th = int(round((0.0 - g.axes[2].start) / g.axes[2].step))
        return np.array([g.flat((y, z, th)) for y in range(g.shape[0])])
    tilt = g.shape[1] // 2
    if hasattr(base.world, "ratio"):
        found = np.isfinite(base.world.ratio[0]).reshape(g.shape).sum(axis=0)
        tilt = int(found.argmax())
    return np.array([g.flat((p, tilt)) for p in range(g.shape[0])])


def probe_states(env, ids: np.ndarray) -> np.ndarray:
    base = env.unwrapped
    out = []
    for i in ids:
        o, _ = base.reset(options={"start": int(i)})
        out.append(o)
    return np.stack(out)
