"""The learner: Transitions from every actor into replay, DQN updates at a fixed replay ratio, weights out.

One loop, never blocked by training for long (one update is milliseconds), so ingest keeps pace and no
Zenoh BLOCK put ever waits near its 5 s limit:

  drain the inbox -> the door (door.py: values the MDP allows, a quota per source key) -> replay;  while
  the replay ratio allows: sample, update;  every K updates publish the weights (finite ones only);
  every N updates and every S seconds checkpoint (tensor copies here, the write on a thread), and
  on SIGTERM;  every stats_every_s publish Stats (with the ingest credit);  every --progress-every a log line.

A restarted learner resumes from run_dir/checkpoint (weights, target, optimiser, counters, RNGs; not the
replay, which it refills from the actors first): a crash loses at most --checkpoint-every-s of learning.

Replay ratio = samples drawn / transitions inserted after the first learning_starts (batch 32, one update
per env step = 32, the single-process default), enforced here so that learning does not change with the
number of actors: at update u the replay holds learning_starts + u transitions, as in `facefind train` (the
first learning_starts are warm-up and earn no updates; a learner that let them do would run its first 2000
updates on the random warm-up data alone). The learner also publishes `wanted_transitions`, the inserts it
can use; actors throttle to their share, so on a shared machine they do not burn the cores the learner
needs (with a live sim they never catch up anyway).

Weights version = the update count; it continues across restarts. Each restart is a new incarnation of
the run id (`<run>.<n>`), so actors holding a newer version from before a crash still take the resumed
weights (a new run id replaces any version).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from facefind_common.rl import checkpoint as ckpt
from facefind_common.rl.dqn import (
    DeviceUnavailable,
    DQNConfig,
    DQNLearner,
    linear_epsilon,
    make_replay,
    priority_beta,
    resolve_device,
)
from facefind_common.rl.replay_memory import Segment, SegmentError
from facefind_common.transport import bus, wire
from facefind_common.utils.progress import ProgressLine, add_progress_flag
from services.learner.door import Door, DoorConfig, priority_bound, source_of, value_problem


@dataclass
class LearnerConfig:
    rig: str = "arm"
    run_dir: Path = Path("runs/learner")
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    mode: str = "client"
    replay_ratio: float = 32.0  # samples per inserted transition = batch 32 / update_every 1, as facefind train
    publish_every: int = 100  # updates between weights messages (divides the evaluator's 5000)
    checkpoint_every: int = 5_000  # updates between checkpoints, and
    checkpoint_every_s: float = 60.0  # seconds: a crash loses at most about this much learning (not the replay)
    progress_every: float = 30.0  # seconds between progress lines in the log (0: none)
    stats_every_s: float = 0.25  # also the actors' throttle signal
    weights_dtype: str = "float32"
    max_updates: int | None = None
    init: str | None = None  # --init: start from these weights (pretrained:NAME, run, file); not on resume
    inbox_capacity: int = 4096  # segments; ~20 transitions each
    device: str = "cpu"  # torch device of the networks and the update (cpu, cuda, mps)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    door: DoorConfig = field(default_factory=DoorConfig)  # value checks and per-source quota (door.py)


class Learner:
    def __init__(self, cfg: LearnerConfig, session):
        self.cfg = cfg
        torch.set_num_threads(cfg.dqn.torch_threads)
        torch.manual_seed(cfg.dqn.seed)
        self.rng = np.random.default_rng(cfg.dqn.seed)
        self.dqn = DQNLearner(cfg.dqn, cfg.device)
        print(f"learner: {'bf16' if self.dqn.bf16 else 'fp32'} update on {self.dqn.device}"
              f"{' (bf16=auto)' if cfg.dqn.bf16 is None else ''}", flush=True)
        self.replay = make_replay(cfg.dqn)
        self.counters = {"env_steps": 0, "episodes": 0, "incarnation": 0}
        ckpt_dir = cfg.run_dir / "checkpoint"
        if ckpt.checkpoint_path(ckpt_dir).exists():
            self.counters.update(ckpt.load(ckpt_dir, self.dqn, cfg.dqn.to_dict(), DQNConfig.RESUME_MUTABLE, self.rng))
            self.counters["incarnation"] = int(self.counters.get("incarnation", 0)) + 1
            print(f"learner: resumed {ckpt_dir} at update {self.dqn.updates}", flush=True)
        elif cfg.init:  # fine-tuning: online and target start from the given weights (fp16 ones are cast)
            from facefind_common.rl.checkpoint import online_weights
            from facefind_common.rl.pretrained import resolve_weights

            self.dqn.online.load_state_dict(online_weights(resolve_weights(cfg.init))[0])
            self.dqn.target.load_state_dict(self.dqn.online.state_dict())
            print(f"learner: starts from {cfg.init}", flush=True)
        self.run_id = f"{_run_name(cfg.run_dir)}.{self.counters['incarnation']}"
        self.counter = wire.DecodeCounter()
        self.door = Door(cfg.door)
        self.max_priority = priority_bound(cfg.dqn.gamma)
        self.inbox = bus.Inbox(session, bus.transitions_key(cfg.rig), capacity=cfg.inbox_capacity,
                               expect=wire.Transitions, counter=self.counter, admit=self.door.admits_key)
        self.episodes_inbox = bus.Inbox(session, bus.episodes_key(cfg.rig), capacity=1024,
                                        expect=wire.EpisodeStats, counter=self.counter)
        self.control = [bus.Inbox(session, key, capacity=16, expect=wire.Control, counter=self.counter)
                        for key in (bus.control_key(cfg.rig), bus.control_key(cfg.rig, "learner"))]
        self.weights_pub = bus.WeightsPublisher(session, cfg.rig)
        self.stats_pub = bus.declare_publisher(session, bus.stats_key(cfg.rig, "learner"))
        self.members = bus.Membership(session, cfg.rig, on_change=self._on_member)
        self.token = bus.declare_alive(session, cfg.rig, "learner")
        self.stop = threading.Event()
        self.writer = ckpt.BackgroundWriter(ckpt_dir)
        self.last_checkpoint = (time.monotonic(), self.dqn.updates)
        self.progress = ProgressLine("learner", every_s=cfg.progress_every)
        self.published_version = -1
        self.stats_values: dict = {}  # the last Stats published
        self._progress_from = (time.monotonic(), self.dqn.updates)
        self.inserted = 0  # this incarnation
        self.updates_here = 0
        self.refused = self.door.totals  # reason -> segments refused (stats: refused/<reason>)
        # Guards against non-finite values (counted): checkpoint_refused, weights_unpublished, weights_restored
        self.guard: dict[str, int] = {}
        self.last_good: dict[str, torch.Tensor] | None = None  # the online weights last published
        self.staleness: list[int] = []
        self.last: dict = {}
        self.recent_success: list[float] = []

    def _on_member(self, event: bus.MemberEvent) -> None:
        print(f"learner: {'joined' if event.joined else 'LEFT'}: {event.component}", flush=True)

    # -- ingest ------------------------------------------------------------------------------------------------
    def ingest(self, msg: wire.Transitions, source: str | None = None) -> bool:
        """Through the door (door.py) into the replay; False if refused (counted per reason and `source`, the
        key's last chunk; the message's own actor id when called without one)."""
        source = msg.actor if source is None else source
        reason = ("wrong_rig" if msg.rig != self.cfg.rig else
                  "wrong_action_space" if msg.n_actions != self.cfg.dqn.n_actions else
                  value_problem(msg, self.cfg.dqn.n_actions, self.max_priority, self.cfg.door.max_segment_steps))
        if reason is None and self.inserted + msg.n_steps > self.credit_limit():
            reason = "not_wanted"  # more than the learner can use: only a flood gets here (door.py)
        if reason is None:
            reason = self.door.take(source, msg.n_steps)  # over_quota, over_total
        if reason is None:
            try:
                self.replay.add_segment(Segment(msg.frames, msg.actions, msg.rewards, msg.terminated,
                                                msg.truncated, msg.weights_version, msg.priorities))
            except (SegmentError, ValueError):
                reason = "bad_segment"
        if reason is not None:
            self.door.refuse(source, reason)
            return False
        self.door.admit(source, msg.n_steps)
        self.inserted += msg.n_steps
        self.door.credit_open = self.inserted < self.credit_limit()
        self.counters["env_steps"] += msg.n_steps
        acted = msg.weights_version[msg.weights_version >= 0]
        if acted.size:
            self.staleness.append(int(self.dqn.updates - acted.mean()))
        return True

    def credit_limit(self) -> float:
        """The most transitions this incarnation admits now: wanted_transitions plus the door's margin."""
        margin = self.cfg.door.credit_margin
        return float("inf") if margin is None else self.wanted_transitions() + margin

    def drain(self, timeout: float) -> int:
        self.door.credit_open = self.inserted < self.credit_limit()  # updates since the last drain add credit
        n = 0
        item = self.inbox.get_raw(timeout)
        while item is not None:
            key, payload = item
            msg = self.counter.decode(payload, expect=wire.Transitions)
            if msg is None:  # the reason is in the wire counters; here, who sent it
                self.door.refuse(source_of(key), "malformed")
            else:
                self.ingest(msg, source_of(key))
            n += 1
            if n >= 256:
                break
            item = self.inbox.get_raw(0)
        for ep in self.episodes_inbox.drain():
            self.counters["episodes"] += 1
            self.recent_success = (self.recent_success + [float(ep.success)])[-100:]
        for c in (m for inbox in self.control for m in inbox.drain()):
            if c.command == "stop":
                self.stop.set()
            elif c.command == "checkpoint":
                self.save()
        return n

    # -- learning ----------------------------------------------------------------------------------------------
    def update_budget(self) -> int:
        """Updates allowed now by the replay ratio (this incarnation's inserts past the warm-up)."""
        if len(self.replay) < self.cfg.dqn.learning_starts:
            return 0
        return int(self.earning_inserts() * self.cfg.replay_ratio / self.cfg.dqn.batch_size) - self.updates_here

    def earning_inserts(self) -> int:
        """Inserts past this incarnation's warm-up (a restarted learner refills its replay first)."""
        return max(0, self.inserted - self.cfg.dqn.learning_starts)

    def wanted_transitions(self) -> int:
        """Inserts this learner can use in the next few seconds: the actors' throttle."""
        lookahead = self.cfg.publish_every * 4
        return self.cfg.dqn.learning_starts + int((self.updates_here + lookahead) * self.cfg.dqn.batch_size
                                                  / self.cfg.replay_ratio)

    def update(self) -> None:
        cfg = self.cfg.dqn
        batch = self.replay.sample(cfg.batch_size, self.rng, beta=priority_beta(self.counters["env_steps"], cfg))
        out = self.dqn.update(batch)
        self.updates_here += 1  # the replay ratio's budget is spent either way
        if "skipped" in out:  # non-finite loss or gradient: nothing applied (counted in dqn.skipped)
            return
        self.last = out
        if cfg.prioritized:
            self.replay.update_priorities(batch.indices, self.last["td_abs"], batch.stamps)
        if self.dqn.updates % self.cfg.publish_every == 0:
            self.publish_weights()
        if self.dqn.updates % self.cfg.checkpoint_every == 0:
            self.checkpoint()

    def publish_weights(self) -> None:
        # Only finite weights go out. Non-finite ones (skipped updates should leave none) are replaced by the
        # last published, with a fresh optimiser state, and nothing is published this time.
        state = self.dqn.online.state_dict()
        if ckpt.nonfinite(state):
            self._count_guard("weights_unpublished")
            if self.last_good is not None:
                self.dqn.online.load_state_dict(self.last_good)
                self.dqn.target.load_state_dict(self.last_good)
                self.dqn.optimizer.state.clear()
                self._count_guard("weights_restored")
            print("learner: non-finite weights not published"
                  + (" (restored the last published)" if self.last_good is not None else ""), flush=True)
            return
        # The actors' epsilon, as facefind train's: linear in the env steps taken in (all actors, all incarnations).
        eps = linear_epsilon(self.counters["env_steps"], self.cfg.dqn)
        self.weights_pub.publish(wire.Weights.from_state_dict(
            state, version=self.dqn.updates, run=self.run_id, dtype=self.cfg.weights_dtype, epsilon=eps))
        self.published_version = self.dqn.updates
        self.last_good = {k: v.detach().clone() for k, v in state.items()}

    def _count_guard(self, what: str) -> None:
        self.guard[what] = self.guard.get(what, 0) + 1

    def save(self) -> None:
        """A checkpoint now, on this thread (on stop and on request)."""
        self.writer.wait()
        try:
            ckpt.save(self.cfg.run_dir / "checkpoint", self.dqn, self.cfg.dqn.to_dict(), self.counters, self.rng)
        except ckpt.NonFiniteCheckpoint as e:
            self._count_guard("checkpoint_refused")
            print(f"learner: {e}", flush=True)
        self.last_checkpoint = (time.monotonic(), self.dqn.updates)

    def checkpoint(self) -> None:
        """A checkpoint written in the background: the loop pays for copying the tensors only (a few ms)."""
        if self.writer.error is not None:
            if isinstance(self.writer.error, ckpt.NonFiniteCheckpoint):
                self._count_guard("checkpoint_refused")
            print(f"learner: checkpoint write failed: {self.writer.error}", flush=True)
            self.writer.error = None
        if self.writer.submit(*ckpt.snapshot(self.dqn, self.cfg.dqn.to_dict(), self.counters, self.rng)):
            self.last_checkpoint = (time.monotonic(), self.dqn.updates)

    def progress_line(self) -> None:
        now, (t, n) = time.monotonic(), self._progress_from
        values = self.stats_values
        self.progress.emit(updates=self.dqn.updates, updates_per_s=(self.dqn.updates - n) / max(now - t, 1e-9),
                           replay=values.get("replay_size", len(self.replay)),
                           ratio=float(values.get("replay_ratio", 0.0)),
                           loss=float(self.last.get("loss", float("nan"))),
                           mean_q=float(self.last.get("mean_q", float("nan"))),
                           epsilon=linear_epsilon(self.counters["env_steps"], self.cfg.dqn),
                           weights=self.published_version, actors=values.get("actors_live", 0),
                           refused=sum(self.door.totals.values()))
        self._progress_from = (now, self.dqn.updates)

    def stats(self, dt: float, ingested: int, updates: int) -> dict:
        sampled = self.updates_here * self.cfg.dqn.batch_size
        live = sorted(c for c in self.members.live if c.startswith("actor") or c.startswith("bridge"))
        values = {
            "updates": self.dqn.updates, "updates_per_s": updates / dt, "ingest_per_s": ingested / dt,
            "replay_size": len(self.replay), "replay_bytes": self.replay.nbytes,
            "replay_ratio": sampled / self.earning_inserts() if self.earning_inserts() else 0.0,
            "replay_ratio_target": self.cfg.replay_ratio, "env_steps": self.counters["env_steps"],
            "episodes": self.counters["episodes"], "wanted_transitions": self.wanted_transitions(),
            "inserted": self.inserted, "staleness": float(np.mean(self.staleness)) if self.staleness else 0.0,
            "loss": self.last.get("loss", float("nan")), "mean_q": self.last.get("mean_q", float("nan")),
            "actor_success_100": float(np.mean(self.recent_success)) if self.recent_success else float("nan"),
            "actors_live": len(live), "actors": ",".join(live)[:200], "run": self.run_id,
            **self.counter.snapshot(), **{f"skipped/{k}": v for k, v in self.dqn.skipped.items()},
            **{f"guard/{k}": v for k, v in self.guard.items()},
            **{f"weights_latest/{k}": v for k, v in self.weights_pub.latest_counts.items()},
        }
        values.update(self.door.stats(wire.MAX_SCALARS - len(values)))  # refused/<reason>, source/<id>/...
        self.staleness.clear()
        return values

    def run(self) -> None:
        self.publish_weights()  # version = updates so far: actors and the evaluator start from it
        last_stats = time.monotonic()
        self._progress_from = (last_stats, self.dqn.updates)
        ingested0, updates0 = self.inserted, self.updates_here
        while not self.stop.is_set():
            budget = self.update_budget()
            self.drain(0.0 if budget > 0 else 0.02)
            for _ in range(min(max(budget, 0), 8)):  # a few updates, then look at the inbox again
                self.update()
            if self.cfg.max_updates is not None and self.dqn.updates >= self.cfg.max_updates:
                break
            now = time.monotonic()
            if now - last_stats >= self.cfg.stats_every_s:
                values = self.stats(now - last_stats, self.inserted - ingested0, self.updates_here - updates0)
                try:
                    self.stats_pub.put(wire.Stats(component="learner", values=values).encode())
                except wire.WireError as e:  # a figure that does not fit Stats: say so, learn on
                    self._count_guard("stats_unsent")
                    if self.guard["stats_unsent"] == 1:
                        print(f"learner: stats not sent: {e}", flush=True)
                last_stats, ingested0, updates0, self.stats_values = now, self.inserted, self.updates_here, values
            since, at = self.last_checkpoint
            if now - since >= self.cfg.checkpoint_every_s and self.dqn.updates > at:
                self.checkpoint()
            if self.progress.due(now):
                self.progress_line()
        self.save()
        self.publish_weights()

    def close(self) -> None:
        for x in (self.inbox, self.episodes_inbox, *self.control, self.members, self.weights_pub):
            x.close()
        self.stats_pub.undeclare()
        self.token.undeclare()


def _run_name(run_dir: Path) -> str:
    import re

    name = re.sub(r"[^A-Za-z0-9_.\-]", "-", Path(run_dir).resolve().name)[:48]
    return name if name and name[0].isalnum() else f"run{name}"


def parse_args(argv=None) -> LearnerConfig:
    from facefind_common.rl import args as rl_args
    from facefind_common.rl.train import parse_overrides
    from facefind_common.utils import cliargs

    p = cliargs.ArgumentParser(prog="python -m services.learner", description=__doc__.splitlines()[0])
    d = LearnerConfig()
    p.add_argument("--rig", choices=["arm", "ptz"], default=d.rig)
    p.add_argument("--run-dir", type=Path, default=d.run_dir, help="checkpoints live here; resumes if present")
    p.add_argument("--connect", action="append", type=cliargs.endpoint, default=None,
                   help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--mode", choices=["client", "peer"], default=d.mode)
    p.add_argument("--replay-ratio", type=cliargs.number_in(0.0, open_low=True), default=None,
                   help="samples per inserted transition (default: batch_size / update_every, as facefind train)")
    p.add_argument("--init", type=rl_args.weights, default=None, metavar="WEIGHTS",
                   help="start from these weights (pretrained:ptz, a run folder or a checkpoint); ignored on resume")
    p.add_argument("--device", default=d.device, help="torch device: cpu (default), cuda, cuda:N or mps")
    p.add_argument("--publish-every", type=int, default=d.publish_every)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, metavar="UPDATES",
                   help=f"checkpoint every this many updates (default {d.checkpoint_every})")
    p.add_argument("--checkpoint-every-s", type=float, default=d.checkpoint_every_s, metavar="SECONDS",
                   help=f"... and at least every this many seconds of learning (default {d.checkpoint_every_s:g})")
    add_progress_flag(p)
    p.add_argument("--weights-dtype", choices=["float32", "float16"], default=d.weights_dtype)
    p.add_argument("--max-updates", type=cliargs.nonnegative_int, default=None)
    p.add_argument("--source-rate", type=cliargs.number_in(0.0), default=d.door.source_rate,
                   metavar="TRANSITIONS_PER_S",
                   help=f"per source key: at most this many transitions per second on average, "
                        f"{d.door.burst_s:g} s of it at once, all sources together {d.door.total_sources:g}x that; "
                        f"the rest is dropped and counted (default {d.door.source_rate:g}; 0: no quota)")
    p.add_argument("--set", action="append", type=rl_args.dqn_override, metavar="KEY=VALUE",
                   help="override a DQNConfig field")
    a = p.parse_args(argv)
    try:
        resolve_device(a.device)
    except DeviceUnavailable as e:
        p.error(f"argument --device: {e}")
    if a.publish_every < 1 or a.checkpoint_every < 1:
        p.error("--publish-every and --checkpoint-every must be >= 1")
    if not a.checkpoint_every_s > 0:
        p.error("argument --checkpoint-every-s: must be > 0")
    if a.run_dir.exists() and not a.run_dir.is_dir():
        p.error(f"argument --run-dir: {a.run_dir} is a file, not a folder")
    try:
        overrides = parse_overrides(a.set or [])
        dqn = DQNConfig(**overrides)
    except ValueError as e:  # each --set passed on its own; together they did not
        p.error(f"argument --set: {str(e).removeprefix('--set: ').removeprefix('--set ')}")
    # A checkpoint from a version with other defaults resumes as it was, not refused into a restart loop.
    dqn, adopted = ckpt.resume_config(a.run_dir / "checkpoint", dqn, frozenset(overrides), DQNConfig.RESUME_MUTABLE)
    if adopted:
        print(f"learner: resuming with the checkpoint's {' '.join(adopted)} (today's defaults differ; "
              "--set one to change it, which the resume then refuses)", flush=True)
    # batch 128 every 4 env steps draws the same 32 samples per transition as batch 32 every step
    ratio = a.replay_ratio if a.replay_ratio is not None else dqn.batch_size / dqn.update_every
    return LearnerConfig(rig=a.rig, run_dir=a.run_dir, connect=tuple(a.connect or d.connect), mode=a.mode,
                         replay_ratio=ratio, publish_every=a.publish_every,
                         checkpoint_every=a.checkpoint_every, checkpoint_every_s=a.checkpoint_every_s,
                         progress_every=a.progress_every, weights_dtype=a.weights_dtype,
                         max_updates=a.max_updates, device=a.device, dqn=dqn, init=a.init,
                         door=DoorConfig(source_rate=a.source_rate))


def main(argv=None) -> int:
    cfg = parse_args(argv)
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    (cfg.run_dir / "learner.json").write_text(json.dumps(
        {**{k: str(v) for k, v in cfg.__dict__.items() if k != "dqn"}, "dqn": cfg.dqn.to_dict()}, indent=2))
    with bus.open_session(cfg.mode, connect=cfg.connect, role="learner") as session:
        learner = Learner(cfg, session)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: learner.stop.set())
        try:
            learner.run()
        finally:
            learner.close()
    return 0


if __name__ == "__main__":
    from facefind_common.utils.cliargs import guarded_main

    sys.exit(guarded_main("python -m services.learner", main))
