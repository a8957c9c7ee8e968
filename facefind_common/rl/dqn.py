"""DQN (paper section 3): config, the learner's update step, epsilon schedules and the single-process loop.

The update step (DQNLearner.update) is the one piece both the single-process `train` loop here and the
distributed learner call: it takes a replay Batch and returns the loss, mean Q and |TD| for priorities.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from facefind_common.core.mdp import N_ACTIONS
from facefind_common.rl.network import QNetwork, fingerprint
from facefind_common.rl.replay_memory import Batch, ReplayBuffer, SegmentBuilder


@dataclass(frozen=True)
class DQNConfig:
    """Every DQN hyperparameter. [paper] = given by the paper; [ours] = the paper does not say, our pick."""

    # --- network / loss ---
    n_actions: int = N_ACTIONS  # [paper] Table 1: 8 actions
    dueling: bool = False  # [ours, off] Wang et al. 2016 head; the paper's net is the plain one (Fig. 3)
    loss: str = "mse"  # [paper] squared TD error. "huber" [ours, off]: Mnih 2015's error clipping
    # [ours] 0.9: episodes are capped at 20 steps and the BFS optimum is 3-4 steps. Measured: at 0.99 the arm
    # run's mean Q rose to 1.9 (above the best return, 1.0) and greedy success fell to 0 by 7.5k updates.
    gamma: float = 0.9
    # [ours, on] van Hasselt 2016: the online net picks a', the target net rates it. The paper's plain DQN
    # target is double_dqn=false. On, with the target period 250 and bf16=auto below: together
    # they reach success 0.9 in half the updates or fewer and hold it better over whole runs on arm
    # (docs/performance.md); the shipped weights were trained with it.
    double_dqn: bool = True
    # [ours, off at 1] paper: one-step (s, a, r, s'); Ape-X/Rainbow use 3. With the other defaults 3 made
    # ptz reach success 0.9 sooner and arm later (docs/performance.md), so it stays 1.
    n_step: int = 1
    # --- optimiser ---
    lr: float = 2.5e-4  # [ours] Adam at Mnih 2015's 2.5e-4; the paper names no optimiser
    adam_eps: float = 1.5e-4  # [ours] Rainbow (Hessel 2018): a larger eps steadies Adam at batch 32
    max_grad_norm: float | None = 10.0  # [ours] safety net (SB3 DQN); rewards lie in [-1, 1], rarely active
    batch_size: int = 32  # [ours] Mnih 2015
    # --- replay ---
    replay_size: int = 50_000  # [ours] the paper's m is not given. 7x the arm's 6825 poses; 353 MB of frames
    prioritized: bool = False  # [ours, off] paper: uniform replay. Schaul 2016 / Ape-X proportional variant
    priority_alpha: float = 0.6  # [ours] Schaul 2016 proportional
    priority_beta0: float = 0.4  # [ours] Schaul 2016; annealed linearly to 1 over total_env_steps
    priority_eps: float = 1e-6  # [ours] keeps zero-error transitions sampleable
    segment_len: int = 64  # [ours] longest segment; the paper's 20-step cap means one segment per episode
    # --- schedule ---
    total_env_steps: int = 40_000  # [ours] the paper gives no run length; paper level came at 2.5k updates
    learning_starts: int = 2_000  # [ours] replay transitions before the first update (~200 random episodes)
    update_every: int = 1  # [ours] env steps per update: replay steps are nearly free, updates are the cost
    # [paper: a target net] [ours: period] in updates. 250, not 500 (the paper's DQN here): each copy
    # carries values one step further back from the face, and the 3-4-step paths want ~4 copies. Alone it
    # halved the updates to success 0.9 but held success worse later on arm; with double DQN it holds it.
    # 125 passed 0.9 at update 1000 on 9 ptz seeds of 10 (250: 14 of 40) but held arm a little
    # lower over whole runs: a candidate, not yet the default (docs/performance.md).
    target_update_period: int = 250
    eps_start: float = 1.0  # [ours] Mnih 2015
    eps_end: float = 0.05  # [ours] between Mnih's 0.1 and CleanRL's 0.01
    eps_decay_steps: int = 12_000  # [ours] env steps: the first 30% of the run (CleanRL uses 10%-50%)
    apex_eps: float = 0.4  # [ours] Ape-X per-actor epsilon base (Horgan 2018)
    apex_alpha: float = 7.0  # [ours] Ape-X per-actor epsilon exponent (Horgan 2018)
    # --- bookkeeping (may change on resume) ---
    eval_every_updates: int = 5_000  # [paper] "we test the models per 5000 iterations" (iteration = update)
    checkpoint_every_updates: int = 10_000  # [ours]
    progress_every_steps: int = 1_000  # [ours] env steps between on_progress calls
    torch_threads: int = 1  # [ours] bench/learner.py: 2 threads win only on an idle 2-core box, collapse 3x when shared
    seed: int = 0  # [ours]
    # --- speed (may change on resume: the same maths, other arithmetic or memory layout) ---
    # [ours] the convolutions under torch.autocast(bfloat16); weights, gradients and Adam stay fp32 (master
    # weights), and so do FC 256, the output layer, the Q-values, the TD target, acting and evaluation.
    # None (auto, the default): bf16 where the CPU computes it natively (AVX512-BF16 or AMX), else fp32
    # (GPUs included: unmeasured); true / false force it. bench/learner.py, AMX CPU, batch 32: 2.0x the fp32
    # updates per CPU second (plain DQN; QNetwork.features_16bit). Alone (plain DQN, period 500) it held
    # success worse later on arm; with double DQN it did not. FC 256 in bf16 made ptz learning ~2x slower in
    # updates, hence fp32 there.
    bf16: bool | None = None
    channels_last: bool = True  # [ours] NHWC weights: 1.08x updates per CPU second at fp32 (bench/learner.py)
    # [ours, off] torch.compile (inductor) of forward + loss; needs a C compiler. Does not pay here: 1.04x at
    # fp32, 0.97x under bf16, after a 110-150 s compile at the first update (bench/learner.py --compile).
    compile: bool = False
    # [ours] torch's fused Adam kernel: the same Adam update as the default foreach one (tests/test_dqn.py
    # compares the weights after 20 updates) in one pass over memory. bench/learner.py: 1.2x the updates per
    # CPU second at fp32 batch 32, where the ~30 small per-parameter kernels of foreach Adam were ~10 % of a step.
    fused_adam: bool = True

    # Fields a resumed run may change: its length, its bookkeeping and how fast the arithmetic runs.
    # Changing anything else (the objective, the optimiser, the replay) would make it a different experiment.
    RESUME_MUTABLE = frozenset({"total_env_steps", "eval_every_updates", "checkpoint_every_updates",
                                "progress_every_steps", "torch_threads", "bf16", "channels_last", "compile",
                                "fused_adam"})

    def __post_init__(self):
        if self.loss not in ("mse", "huber"):
            raise ValueError(f"loss must be 'mse' or 'huber', got {self.loss!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma}")
        for name in ("n_step", "batch_size", "replay_size", "update_every", "target_update_period",
                     "segment_len", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DQNConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown DQNConfig fields: {sorted(unknown)}")
        return cls(**d)


def linear_epsilon(step: int, cfg: DQNConfig) -> float:
    """eps_start -> eps_end linearly over eps_decay_steps env steps, then eps_end."""
    frac = min(1.0, step / cfg.eps_decay_steps) if cfg.eps_decay_steps > 0 else 1.0
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def apex_epsilon(i: int, n_actors: int, eps: float = 0.4, alpha: float = 7.0) -> float:
    """Ape-X's fixed per-actor epsilon: eps_i = eps^(1 + alpha * i / (N - 1)), i = 0 .. N-1."""
    if not 0 <= i < n_actors:
        raise ValueError(f"actor index {i} outside 0..{n_actors - 1}")
    return eps if n_actors == 1 else eps ** (1.0 + alpha * i / (n_actors - 1))


def make_replay(cfg: DQNConfig) -> ReplayBuffer:
    return ReplayBuffer(cfg.replay_size, n_step=cfg.n_step, gamma=cfg.gamma, prioritized=cfg.prioritized,
                        alpha=cfg.priority_alpha, beta=cfg.priority_beta0, priority_eps=cfg.priority_eps,
                        n_actions=cfg.n_actions)


def priority_beta(env_steps: int, cfg: DQNConfig) -> float:
    """Importance-sampling exponent, beta0 -> 1 linearly over the run (Schaul et al. 2016)."""
    return cfg.priority_beta0 + (1.0 - cfg.priority_beta0) * min(1.0, env_steps / cfg.total_env_steps)


class DQNLearner:
    """Online and target Q-networks, the optimiser, and the update step.

    `updates` counts optimiser steps; it is also the weights version actors see.
    """

    def __init__(self, cfg: DQNConfig, device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.device = resolve_device(device)
        self.bf16 = uses_bf16(cfg, self.device)
        layout = torch.channels_last if cfg.channels_last else torch.contiguous_format
        self.online = QNetwork(cfg.n_actions, cfg.dueling).to(self.device, memory_format=layout)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = _adam(self.online.parameters(), cfg)
        self.updates = 0
        self.skipped: dict[str, int] = {}  # updates not applied, by reason (nonfinite_loss, nonfinite_grad)
        # Compiled: the forward passes and the loss (and, through AOTAutograd, their backward). The modules
        # themselves stay plain, so state_dict keys, fingerprints and checkpoints do not change with the flag.
        self._forward_loss = torch.compile(self._forward_loss_eager) if cfg.compile else self._forward_loss_eager

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.online)

    def update(self, batch: Batch) -> dict:
        """One gradient step on a replay batch; syncs the target every target_update_period updates.

        Returns floats "loss", "mean_q" (batch mean of max_a Q(s, a), the curve of Mnih 2015 and the
        paper's Fig. 5), "grad_norm" (before clipping; nan without clipping) and "td_abs" (B,) numpy, the
        |TD errors| to use as priorities. A non-finite loss or gradient applies nothing (weights, optimiser
        and `updates` stay as they were): the result then has "skipped" (the reason, counted in `skipped`).
        """
        def t(a: np.ndarray, dtype: torch.dtype) -> torch.Tensor:  # zero-copy when dtype and device match
            return torch.from_numpy(np.ascontiguousarray(a)).to(self.device, dtype)

        return self.update_tensors(
            t(batch.obs, torch.uint8), t(batch.actions, torch.int64), t(batch.rewards, torch.float32),
            t(batch.next_obs, torch.uint8), t(batch.discount(self.cfg.gamma), torch.float32),
            t(batch.is_weights, torch.float32),
        )

    def update_tensors(self, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
                       next_obs: torch.Tensor, discount: torch.Tensor, is_weights: torch.Tensor) -> dict:
        """The update on tensors already on the device. discount = gamma^n' * (1 - terminated):
        target = r + discount * max_a' Q_target(s', a'); truncated windows keep their discount (bootstrap)."""
        loss, q_all, td = self._forward_loss(obs, actions, rewards, next_obs, discount, is_weights)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float("nan")
        if self.cfg.max_grad_norm is not None:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.max_grad_norm))
        loss_value = float(loss.detach())
        # A non-finite loss or gradient would make every weight NaN at once: skip the step, keep the weights.
        skip = ("nonfinite_loss" if not math.isfinite(loss_value) else
                "nonfinite_grad" if not math.isfinite(grad_norm if self.cfg.max_grad_norm is not None
                                                      else self._grad_norm()) else None)
        if skip is not None:
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped[skip] = self.skipped.get(skip, 0) + 1
            return {"skipped": skip, "loss": loss_value, "mean_q": float("nan"), "grad_norm": grad_norm,
                    "td_abs": np.full(len(td), np.nan, np.float32)}
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.cfg.target_update_period == 0:
            self.sync_target()
        return {"loss": loss_value, "mean_q": float(q_all.detach().max(dim=1).values.mean()),
                "grad_norm": grad_norm,
                "td_abs": td.detach().abs().cpu().numpy()}

    def _grad_norm(self) -> float:
        grads = [p.grad for p in self.online.parameters() if p.grad is not None]
        return float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0

    def _forward_loss_eager(self, obs, actions, rewards, next_obs, discount, is_weights):
        """(loss, Q(s, .), TD errors), all fp32: under bf16 only the network passes run in bfloat16."""
        with torch.autocast(self.device.type, torch.bfloat16, enabled=self.bf16):
            with torch.no_grad():
                q_next_all = self.target(next_obs).float()
                if self.cfg.double_dqn:
                    best = self.online(next_obs).argmax(dim=1, keepdim=True)
                    q_next = q_next_all.gather(1, best).squeeze(1)
                else:
                    q_next = q_next_all.max(dim=1).values
                target = rewards + discount * q_next
            q_all = self.online(obs).float()
        q = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
        td = q - target
        # Huber: 0.5 td^2 inside |td| <= 1, linear outside (Mnih 2015's clipped error derivative).
        huber = self.cfg.loss == "huber"
        per_sample = F.smooth_l1_loss(q, target, reduction="none", beta=1.0) if huber else td.square()
        return (is_weights * per_sample).mean(), q_all, td

    def sync_target(self) -> None:
        self.target.load_state_dict(self.online.state_dict())

    def q_values(self, obs) -> np.ndarray:
        """Q(s, .) for a batch of uint8 frames (numpy or torch), as numpy (N, n_actions)."""
        with torch.inference_mode():
            return self.online(_as_tensor(obs, self.device)).cpu().numpy()

    def act(self, obs) -> np.ndarray:
        """Greedy actions (N,) for a batch of uint8 frames."""
        with torch.inference_mode():
            return self.online(_as_tensor(obs, self.device)).argmax(dim=1).cpu().numpy()


DEVICES = ("cpu", "cuda", "mps")


def uses_bf16(cfg: DQNConfig, device: torch.device) -> bool:
    """Whether the update runs under bf16 on `device`: cfg.bf16, with None (auto) resolved by native_bf16."""
    return native_bf16(device) if cfg.bf16 is None else cfg.bf16


def native_bf16(device: torch.device) -> bool:
    """Whether DQNConfig.bf16=None (auto) picks bf16 here: a CPU with AVX512-BF16 or AMX, where it was measured
    to pay. Without them oneDNN emulates bf16, slower than fp32; GPUs were not measured."""
    if device.type != "cpu":
        return False
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without these probes
        return False


class DeviceUnavailable(ValueError):
    """The requested torch device does not exist on this machine (CLIs turn it into exit status 2)."""


def resolve_device(device: str | torch.device) -> torch.device:
    """torch.device for 'cpu', 'cuda', 'cuda:N' or 'mps', or DeviceUnavailable saying why not."""
    try:
        d = torch.device(device)
    except RuntimeError:
        d = None
    if d is None or d.type not in DEVICES:
        raise DeviceUnavailable(f"device {str(device)!r}: expected one of {', '.join(DEVICES)}")
    if d.type == "cuda" and not torch.cuda.is_available():
        raise DeviceUnavailable(f"device {str(device)!r}: this torch ({torch.__version__}) sees no CUDA GPU")
    if d.type == "cuda" and d.index is not None and d.index >= torch.cuda.device_count():
        raise DeviceUnavailable(f"device {str(device)!r}: only {torch.cuda.device_count()} CUDA device(s)")
    if d.type == "mps" and not torch.backends.mps.is_available():
        raise DeviceUnavailable(f"device {str(device)!r}: MPS (Apple GPU) is not available here")
    return d


def _adam(params, cfg: DQNConfig) -> torch.optim.Adam:
    # Fused Adam walks param, grad and state as flat memory: checkpoint.load gives loaded state its
    # parameter's (channels_last) layout, else the state would be applied to the wrong elements.
    if cfg.fused_adam:
        return torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps, fused=True)
    return torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps)


def _as_tensor(obs, device: torch.device) -> torch.Tensor:
    t = obs if isinstance(obs, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(obs, dtype=np.uint8))
    return t.to(device)


def epsilon_greedy(learner: DQNLearner, obs: np.ndarray, eps: float, rng: np.random.Generator) -> int:
    """One action for one frame: uniform with probability eps, else greedy (no forward pass then)."""
    if rng.random() < eps:
        return int(rng.integers(learner.cfg.n_actions))
    return int(learner.act(obs[None])[0])


# ---- the single-process loop ----------------------------------------------------------------------------

EvalFn = Callable[[DQNLearner], dict]
ProgressFn = Callable[[dict], None]


@dataclass
class TrainResult:
    learner: DQNLearner
    stats: dict  # the last progress stats (env_steps, updates, episodes, epsilon, loss, ...)
    evals: list[dict]


def train(env, cfg: DQNConfig, *, eval_fn: EvalFn | None = None, on_progress: ProgressFn | None = None,
          checkpoint_dir: str | Path | None = None, resume: bool = False,
          device: str | torch.device = "cpu", stop: Callable[[], bool] | None = None,
          init: dict[str, torch.Tensor] | None = None) -> TrainResult:
    """Train a DQN on a Gymnasium env that follows the facefind env contract.

    init: online-network tensors to start from (fine-tuning, e.g. pretrained weights); ignored on resume.

    eval_fn(learner) -> dict is called every eval_every_updates updates and at the end; each result (with
    "updates" and "env_steps" added) goes to on_progress as stats["eval"] and into TrainResult.evals.
    With checkpoint_dir, a checkpoint is written every checkpoint_every_updates updates and at the end, and
    the best evaluation's weights (success, then fewer steps) to checkpoint_dir/best; resume=True continues
    from the one there (counters, weights, optimiser, RNG; the replay refills).
    stop() -> True ends the run early, like reaching total_env_steps (final eval and checkpoint included).
    """
    from facefind_common.rl import (
        checkpoint as ckpt,  # checkpoint imports nothing from here; this keeps the graph acyclic
    )

    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    learner = DQNLearner(cfg, device)
    if init is not None and not resume:
        learner.online.load_state_dict(init)  # casts (pretrained weights ship as fp16)
        learner.target.load_state_dict(learner.online.state_dict())
    replay = make_replay(cfg)
    counters = {"env_steps": 0, "episodes": 0}
    if resume:
        if checkpoint_dir is None:
            raise ValueError("resume=True needs checkpoint_dir")
        counters = ckpt.load(Path(checkpoint_dir), learner, cfg.to_dict(), cfg.RESUME_MUTABLE, rng)

    builder = SegmentBuilder(cfg.segment_len)
    recent_success: deque[float] = deque(maxlen=100)
    recent_return: deque[float] = deque(maxlen=100)
    evals: list[dict] = []
    last: dict = {}
    ep_return = 0.0
    t0, steps0, updates0 = time.perf_counter(), counters["env_steps"], learner.updates

    def stats(**extra) -> dict:
        dt = max(time.perf_counter() - t0, 1e-9)
        return {
            "env_steps": counters["env_steps"], "updates": learner.updates, "episodes": counters["episodes"],
            "epsilon": linear_epsilon(counters["env_steps"], cfg), "replay_size": len(replay),
            "loss": last.get("loss", math.nan), "mean_q": last.get("mean_q", math.nan),
            "success_rate_100": float(np.mean(recent_success)) if recent_success else math.nan,
            "return_100": float(np.mean(recent_return)) if recent_return else math.nan,
            "env_steps_per_s": (counters["env_steps"] - steps0) / dt,
            "updates_per_s": (learner.updates - updates0) / dt, **extra,
        }

    def save() -> None:
        if checkpoint_dir is not None:
            ckpt.save(Path(checkpoint_dir), learner, cfg.to_dict(), counters, rng)

    best: list[tuple[float, float]] = []
    if resume and checkpoint_dir is not None:  # a resumed run keeps its best so far
        best += [k for k in [ckpt.best_key(Path(checkpoint_dir) / "best")] if k is not None]

    def run_eval() -> None:
        if eval_fn is not None:
            result = {"updates": learner.updates, "env_steps": counters["env_steps"], **eval_fn(learner)}
            evals.append(result)
            # The curves are not monotone (Fig 6): keep the best-evaluated weights for deployment as well.
            key = ckpt.eval_key(result)
            if checkpoint_dir is not None and math.isfinite(sum(key)) and (not best or key > best[0]):
                best[:] = [key]
                kept = {k: result[k] for k in ("updates", "success_rate", "avg_steps", "avg_reward", "gap")
                        if k in result}
                ckpt.save(Path(checkpoint_dir) / "best", learner, cfg.to_dict(), {**counters, "eval": kept}, rng)
            if on_progress is not None:
                on_progress(stats(eval=result))

    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    builder.start(obs)
    while counters["env_steps"] < cfg.total_env_steps and not (stop is not None and stop()):
        eps = linear_epsilon(counters["env_steps"], cfg)
        action = epsilon_greedy(learner, obs, eps, rng)
        next_obs, reward, terminated, truncated, info = env.step(action)
        counters["env_steps"] += 1
        ep_return += float(reward)
        seg = builder.step(action, reward, next_obs, terminated, truncated, weights_version=learner.updates)
        if seg is not None:
            replay.add_segment(seg)
        if terminated or truncated:
            counters["episodes"] += 1
            recent_success.append(float(bool(info.get("success", False))))
            recent_return.append(ep_return)
            ep_return = 0.0
            obs, _ = env.reset()
            builder.start(obs)
        else:
            obs = next_obs

        if len(replay) >= cfg.learning_starts and counters["env_steps"] % cfg.update_every == 0:
            batch = replay.sample(cfg.batch_size, rng, beta=priority_beta(counters["env_steps"], cfg))
            out = learner.update(batch)
            if "skipped" not in out:  # a skipped update leaves `updates` as it was: no second eval at it
                last = out
                if cfg.prioritized:
                    replay.update_priorities(batch.indices, last["td_abs"], batch.stamps)
                if learner.updates % cfg.eval_every_updates == 0:
                    run_eval()
                if learner.updates % cfg.checkpoint_every_updates == 0:
                    save()
        if on_progress is not None and counters["env_steps"] % cfg.progress_every_steps == 0:
            on_progress(stats())

    if not evals or evals[-1]["updates"] != learner.updates:
        run_eval()
    save()
    return TrainResult(learner, stats(), evals)
