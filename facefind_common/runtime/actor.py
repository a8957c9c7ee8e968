"""The actor: runs episodes of a facefind env with the newest weights it has, and ships the experience.

One loop: act epsilon-greedily, step the env, cut the episode into Transitions segments, publish them with
EpisodeStats, poll for newer weights between steps (a RingChannel(1) subscriber: never blocks, never queues
stale weights), and publish Stats every couple of seconds.

Learner away: Zenoh drops a put that no subscriber wants, so the actor watches the learner's liveliness
token and, while it is absent, keeps its segments in a bounded buffer that DROPS THE OLDEST (counted as
`dropped_segments`); the buffer is flushed when the learner is back. The one pause: before it has heard
from any learner (start-up), an actor produces at most its share of a default learning_starts (2000 / N)
and waits; after that it follows the learner's `wanted_transitions` credit, less what it has stepped and not
yet shipped (the learner's `inserted` cannot count that).

The same loop runs as the evaluator (`--evaluate`): greedy, on the held-out starts, the paper's protocol
every `eval_every` weights versions, publishing EvalResult instead of transitions.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from facefind_common.rl import args as rl_args
from facefind_common.rl.dqn import DQNConfig, apex_epsilon, linear_epsilon
from facefind_common.rl.network import QNetwork
from facefind_common.rl.replay_memory import SegmentBuilder
from facefind_common.transport import bus, wire
from facefind_common.transport.credit import IngestCredit
from facefind_common.utils import cliargs
from facefind_common.utils.progress import DEFAULT_EVERY_S, ProgressLine, add_progress_flag


@dataclass
class ActorConfig:
    rig: str = "arm"
    actor_id: str = "actor-0"
    env: str = "replay"  # replay | sim | corridor (tests)
    dataset: str | None = None
    persons: str = "0"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    mode: str = "client"
    index: int = 0  # this actor's index among n_actors (Ape-X epsilon)
    n_actors: int = 1
    # linear: facefind train's schedule, as the learner's weights carry it (the paper's single schedule, the
    # default); apex: the Ape-X per-actor epsilon, an extension like the DQN ones (off by default); or a float
    epsilon: str = "linear"
    segment_len: int = 20  # publish every k steps at most; episodes are <= 20 steps, so one per episode
    buffer_segments: int = 2_000  # bounded buffer while the learner is away (drop oldest)
    stats_every_s: float = 2.0
    seed: int = 0
    max_episodes: int | None = None  # for tests and benchmarks
    torch_threads: int = 1
    weights: str | None = None  # a checkpoint to act with; weights on the bus are then ignored (deployment)
    device: str = "cpu"  # torch device of the policy network (cpu, cuda, mps)
    progress_every: float = DEFAULT_EVERY_S  # seconds between progress lines in the log (0: none)


def build_env(rig: str, env: str, dataset: str | None, persons: str, variants: str | None = None,
              augment=None, randomise=None):
    """augment (rl.augment.AugmentConfig): replay states perturbed per episode; randomise
    (sim.randomise.Randomisation): live-sim domain randomisation (docs/generalisation.md)."""
    from facefind_common.envs.capture import parse_persons
    from facefind_common.envs.env import make_replay_env, make_sim_env
    from facefind_common.rl.train import default_capture

    if env == "corridor":  # the tiny test env (facefind_common.envs.testenv): end-to-end tests without the sim
        from facefind_common.envs.testenv import CorridorEnv

        return CorridorEnv()
    ids = parse_persons(persons)
    vs = parse_persons(variants) if variants else None  # capture variants (ptz: the paper's two image sets)
    if env == "sim":
        return make_sim_env(rig, ids, (vs or (0,))[0], randomise=randomise)
    return make_replay_env(dataset or default_capture(rig, ids, vs or (0,)), rig=rig, persons=list(ids),
                           variants=list(vs) if vs else None, augment=augment)


def _heads() -> dict[str, bool]:
    """arch fingerprint -> dueling, for the two heads a learner may train (DQNConfig.dueling)."""
    return {wire.arch_fingerprint(QNetwork(dueling=d).state_dict()): d for d in (False, True)}


class Policy:
    """The online network as the actor holds it: swapped in place when newer weights arrive. It follows the
    learner's head (plain or dueling); weights of any other architecture are refused and counted."""

    HEADS = _heads()
    # A checkpoint file keeps no tensor order and the fingerprint is over the network's own order, so a file's
    # tensors are matched to a head by their names and shapes.
    LAYOUTS = {frozenset((k, tuple(t.shape)) for k, t in QNetwork(dueling=d).state_dict().items()): arch
               for arch, d in HEADS.items()}

    def __init__(self, device: str = "cpu"):
        self.device = torch.device(device)
        self.net = QNetwork().to(self.device).eval()
        self.arch = wire.arch_fingerprint(self.net.state_dict())  # what Weights.from_state_dict stamps
        self.version = wire.NO_WEIGHTS
        self.run: str | None = None
        self.schedule_epsilon: float | None = None  # the linear epsilon the learner's weights carry
        self.refused = 0

    def load(self, weights: wire.Weights) -> bool:
        if weights.arch != self.arch:
            if weights.arch not in self.HEADS:
                self.refused += 1  # weights of another architecture: keep acting with what we have
                return False
            self.net = QNetwork(dueling=self.HEADS[weights.arch]).to(self.device).eval()
            self.arch = weights.arch
        self.net.load_state_dict(weights.state_dict())
        self.version, self.run, self.schedule_epsilon = weights.version, weights.run, weights.epsilon
        return True

    def load_file(self, path: str) -> None:
        """Pins the policy to a checkpoint's online network (deployment); CheckpointError says why not."""
        from facefind_common.rl.checkpoint import CheckpointError, online_weights
        from facefind_common.rl.pretrained import resolve_weights

        tensors, updates = online_weights(resolve_weights(path))  # a file, a run folder or pretrained:ptz
        arch = self.LAYOUTS.get(frozenset((k, tuple(t.shape)) for k, t in tensors.items()))  # None: refused below
        weights = wire.Weights.from_state_dict(tensors, version=updates, run="file", arch=arch)
        if not self.load(weights):
            raise CheckpointError(f"{path}: not a facefind Q-network (architecture {weights.arch})")

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.net(torch.from_numpy(np.ascontiguousarray(obs)).to(self.device)).cpu().numpy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.q_values(obs).argmax(axis=1)


def epsilon_for(cfg: ActorConfig, policy: Policy) -> float:
    if cfg.epsilon == "apex":
        return apex_epsilon(cfg.index, cfg.n_actors) if cfg.n_actors > 1 else 0.4
    if cfg.epsilon == "linear":
        if policy.schedule_epsilon is not None:
            return policy.schedule_epsilon  # the learner's: linear in the env steps it has taken in
        # Weights from a file, or none yet: the default schedule at the env steps that `version` updates stand
        # for in facefind train (learning_starts, then one update per update_every steps).
        d = DQNConfig()
        if policy.version == wire.NO_WEIGHTS:
            return d.eps_start
        return linear_epsilon(policy.version * d.update_every + d.learning_starts, d)
    return float(cfg.epsilon)


class Actor:
    def __init__(self, cfg: ActorConfig, session, env=None):
        self.cfg = cfg
        torch.set_num_threads(cfg.torch_threads)  # several actors share the cores with the learner
        self.session = session
        self.env = env if env is not None else build_env(cfg.rig, cfg.env, cfg.dataset, cfg.persons)
        self.policy = Policy(cfg.device)
        if cfg.weights:
            self.policy.load_file(cfg.weights)
        self.counter = wire.DecodeCounter()
        self.weights = bus.WeightsSubscriber(session, cfg.rig, counter=self.counter)
        self.pub_transitions = bus.declare_publisher(session, bus.transitions_key(cfg.rig, cfg.actor_id))
        self.pub_episodes = bus.declare_publisher(session, bus.episodes_key(cfg.rig, cfg.actor_id))
        self.pub_stats = bus.declare_publisher(session, bus.stats_key(cfg.rig, cfg.actor_id))
        self.token = bus.declare_alive(session, cfg.rig, cfg.actor_id)
        self.members = bus.Membership(session, cfg.rig)
        self.control = [bus.Inbox(session, key, capacity=16, expect=wire.Control, counter=self.counter)
                        for key in (bus.control_key(cfg.rig), bus.control_key(cfg.rig, cfg.actor_id))]
        # The learner's ingest credit (module doc of services.learner): stay within our share of it.
        self.learner_stats = bus.Inbox(session, bus.stats_key(cfg.rig, "learner"), capacity=8, expect=wire.Stats,
                                       counter=self.counter)
        self.credit = IngestCredit(split=True)  # our share of it
        self.initial_allowance = DQNConfig().learning_starts // max(cfg.n_actors, 1)
        self.throttled_s = 0.0
        self.stop = threading.Event()
        self.buffer: deque[bytes] = deque(maxlen=cfg.buffer_segments)
        self.buffer_steps: deque[int] = deque(maxlen=cfg.buffer_segments)  # steps of each buffered segment
        self.unshipped_steps = 0  # stepped but not yet on the wire: the open segment and the buffer
        self.rng = np.random.default_rng(cfg.seed + 7919 * cfg.index)
        self.env_steps = 0
        self.episodes = 0
        self.dropped_segments = 0
        self.published_segments = 0
        self.weight_swaps = 0
        # The log's progress line: steps/s over the interval, success of the last 100 episodes, and staleness
        # against the learner's update count when its Stats reach us (they carry `updates`).
        self.progress = ProgressLine(cfg.actor_id, cfg.progress_every)
        self.recent_success: deque[bool] = deque(maxlen=100)
        self.learner_updates: int | None = None
        self._progress_at = (time.monotonic(), 0)  # (time, env_steps) of the last progress line
        self._fetch: threading.Thread | None = None
        self._fetched: wire.Weights | None = None
        self._fetched_at_leaves: int | None = 0  # the learner's departures when the last fetch began (None: again)

    # -- weights: never block the loop; at most one fetch in flight ------------------------------------------
    def _maybe_fetch(self) -> None:
        if self._fetch and self._fetch.is_alive():
            return
        # No weights yet, or the learner is back after being away (a partition, a restart): ask for its newest
        # at once instead of waiting up to publish_every updates for the next put (docs/multihost.md).
        back = self.weights.learner_leaves != self._fetched_at_leaves and self.learner_present()
        if self.policy.version != wire.NO_WEIGHTS and not back:
            return
        self._fetched_at_leaves = self.weights.learner_leaves

        def fetch():
            self._fetched = bus.fetch_latest_weights(self.session, self.cfg.rig, timeout=1.0, counter=self.counter)
            if self._fetched is None and back:
                self._fetched_at_leaves = None  # its queryable is not back yet: ask again on a later step

        self._fetch = threading.Thread(target=fetch, daemon=True)
        self._fetch.start()

    def poll_weights(self) -> None:
        if self.cfg.weights:
            self.weights.poll()  # pinned to a file: drain, never swap
            return
        new = self.weights.poll()
        if new is None and self._fetched is not None:
            new, self._fetched = self.weights.offer(self._fetched), None
        if new is not None and self.policy.load(new):
            self.weight_swaps += 1
        self._maybe_fetch()

    # -- publishing --------------------------------------------------------------------------------------------
    def learner_present(self) -> bool:
        return "learner" in self.members.live

    def ship(self, payload: bytes, n_steps: int) -> None:
        """Queue one segment of n_steps transitions; it goes out now if a learner is there."""
        if len(self.buffer) == self.buffer.maxlen:
            self.dropped_segments += 1  # learner away too long: the oldest goes (append drops it)
            self.unshipped_steps -= self.buffer_steps[0]
        self.buffer.append(payload)
        self.buffer_steps.append(n_steps)
        self.flush()

    def flush(self) -> None:
        if not self.learner_present():
            return
        while self.buffer:
            self.pub_transitions.put(self.buffer.popleft())
            self.unshipped_steps -= self.buffer_steps.popleft()
            self.published_segments += 1

    def segment_message(self, seg, episode: int, first_step: int, poses, faces=None) -> bytes:
        """`faces`: the env's normalised face box (or None) per frame, sent when the env reports them."""
        if faces is not None:
            from facefind_common.envs.env import faces_array

            faces = faces_array(faces)
        return wire.Transitions(
            rig=self.cfg.rig, actor=self.cfg.actor_id, run=self.policy.run, episode=episode, first_step=first_step,
            frames=seg.frames.reshape(len(seg.frames), 84, 84), actions=seg.actions.astype(np.uint8),
            rewards=seg.rewards,
            terminated=seg.terminated, truncated=seg.truncated, weights_version=seg.weights_version,
            poses=np.asarray(poses, np.float32) if len(poses[0]) else None, faces=faces, real=False,
        ).encode()

    def stats(self, rate: float) -> dict:
        return {"env_steps": self.env_steps, "episodes": self.episodes, "env_steps_per_s": rate,
                "epsilon": epsilon_for(self.cfg, self.policy), "weights_version": self.policy.version,
                "weights_run": self.policy.run or "",
                "weight_swaps": self.weight_swaps, "buffered_segments": len(self.buffer),
                "dropped_segments": self.dropped_segments, "published_segments": self.published_segments,
                "refused_weights": self.policy.refused, "learner_present": self.learner_present(),
                "throttled_s": self.throttled_s,
                **self.counter.snapshot()}

    def throttled(self) -> bool:
        """True while this actor is ahead of what the learner can use (replay env actors are fast)."""
        for msg in self.learner_stats.drain():
            v = msg.values
            if isinstance(v.get("updates"), int | float):
                self.learner_updates = int(v["updates"])
            # What this actor stepped and has not shipped is not in `inserted` yet (transport/credit.py).
            self.credit.read(v, pending=self.unshipped_steps)
        if self.credit.credit is None:
            # No word from a learner yet (start-up: it is still importing torch). Produce no more than its
            # share of a default learning_starts: a fast replay actor would otherwise buffer tens of
            # thousands of random steps that the learner then works through for minutes at the replay ratio.
            return self.env_steps >= self.initial_allowance
        if not self.learner_present():
            return False  # a learner seen before and gone: keep running into the drop-oldest buffer
        return not self.credit.allows()

    def progress_figures(self, now: float | None = None) -> dict:
        """The progress line's figures; env steps/s over the time since the previous call."""
        now = time.monotonic() if now is None else now
        t, steps = self._progress_at
        self._progress_at = (now, self.env_steps)
        version = self.policy.version
        out = {"env_steps": self.env_steps, "env_steps_per_s": (self.env_steps - steps) / max(now - t, 1e-9),
               "episodes": self.episodes,
               "success_100": float(np.mean(self.recent_success)) if self.recent_success else float("nan"),
               "epsilon": float(epsilon_for(self.cfg, self.policy)),
               "weights": "none" if version == wire.NO_WEIGHTS else version}
        if self.learner_updates is not None and version != wire.NO_WEIGHTS and not self.cfg.weights:
            out["staleness"] = self.learner_updates - version
        if not self.learner_present():
            out["learner"] = "away"
        if self.dropped_segments:
            out["dropped_segments"] = self.dropped_segments
        return out

    def handle_control(self) -> None:
        for msg in (m for inbox in self.control for m in inbox.drain()):
            if msg.command == "stop":
                self.stop.set()

    # -- the loop ------------------------------------------------------------------------------------------------
    def run(self) -> None:
        cfg = self.cfg
        builder = SegmentBuilder(cfg.segment_len)
        obs, info = self.env.reset(seed=int(self.rng.integers(2**31)))
        builder.start(obs)
        poses, first_step, t_in_episode, ep_return = [info.get("pose", ())], 0, 0, 0.0
        has_faces = "face" in info  # the rig envs report boxes; the corridor test env does not
        faces = [info.get("face")]
        start_pose = info.get("pose", ())
        last_stats, steps_at_stats = time.monotonic(), 0
        while not self.stop.is_set():
            self.poll_weights()
            now = time.monotonic()
            if now - last_stats >= cfg.stats_every_s:  # also while throttled: the status table shows why
                self.handle_control()
                rate = (self.env_steps - steps_at_stats) / (now - last_stats)
                self.pub_stats.put(wire.Stats(component=cfg.actor_id, values=self.stats(rate)).encode())
                last_stats, steps_at_stats = now, self.env_steps
            if self.progress.due(now):
                self.progress.emit(**self.progress_figures(now))
            if self.buffer:
                self.flush()  # the learner is back (or has just come up): send what waited for it
            if self.throttled():
                t = time.monotonic()
                self.stop.wait(0.005)
                self.throttled_s += time.monotonic() - t
                continue
            eps = epsilon_for(cfg, self.policy)
            if self.rng.random() < eps:
                action = int(self.rng.integers(8))
            else:
                action = int(self.policy.act(obs[None])[0])
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.env_steps += 1
            self.credit.spend()
            self.unshipped_steps += 1
            t_in_episode += 1
            ep_return += float(reward)
            poses.append(info.get("pose", ()))
            faces.append(info.get("face"))
            seg = builder.step(action, reward, obs, terminated, truncated, weights_version=self.policy.version)
            if seg is not None:
                self.ship(self.segment_message(seg, self.episodes, first_step, poses,
                                               faces if has_faces else None), len(seg.actions))
                first_step, poses, faces = t_in_episode, poses[-1:], faces[-1:]
            if terminated or truncated:
                self.pub_episodes.put(wire.EpisodeStats(
                    rig=cfg.rig, actor=cfg.actor_id, episode=self.episodes, steps=t_in_episode,
                    episode_return=ep_return, success=bool(info["success"]), epsilon=eps,
                    weights_version=self.policy.version, start_pose=tuple(start_pose)).encode())
                self.recent_success.append(bool(info["success"]))
                self.episodes += 1
                if cfg.max_episodes is not None and self.episodes >= cfg.max_episodes:
                    break
                obs, info = self.env.reset()
                builder.start(obs)
                start_pose = info.get("pose", ())
                poses, first_step, t_in_episode, ep_return = [start_pose], 0, 0, 0.0
                faces = [info.get("face")]

    def close(self) -> None:
        if self._fetch is not None:
            self._fetch.join(3.0)  # a get() in flight holds the session: closing under it raises "Already borrowed"
        for x in (*self.control, self.learner_stats, self.members, self.weights):
            x.close()
        for p in (self.pub_transitions, self.pub_episodes, self.pub_stats):
            p.undeclare()
        self.token.undeclare()
        self.env.close()


def parse_args(argv=None) -> tuple[ActorConfig, argparse.Namespace]:
    """Every argument and file is checked here, before a session or an env exists (ops.cliargs)."""
    p = cliargs.ArgumentParser(prog="python -m services.actor", description=__doc__.splitlines()[0])
    d = ActorConfig()
    p.add_argument("--rig", choices=["arm", "ptz"], default=d.rig)
    p.add_argument("--id", dest="actor_id", default=None,
                   help="unique component id (default actor-<index>; 'auto': actor-<hostname>, for scaled replicas)")
    p.add_argument("--env", choices=["replay", "sim", "corridor"], default=d.env)
    p.add_argument("--dataset", type=rl_args.capture_file, default=None,
                   help="capture .mcap for replay (default: captured on first use)")
    p.add_argument("--persons", type=cliargs.persons, default=d.persons, help="person ids, e.g. 0-9,12")
    p.add_argument("--connect", action="append", type=cliargs.endpoint, default=None,
                   help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--mode", choices=["client", "peer"], default=d.mode)
    p.add_argument("--index", type=cliargs.nonnegative_int, default=d.index)
    p.add_argument("--n-actors", type=cliargs.positive_int, default=d.n_actors)
    p.add_argument("--epsilon", default=d.epsilon, type=cliargs.epsilon_arg,
                   help="linear | apex | a fixed value in [0, 1]")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--weights", type=rl_args.weights, default=None, metavar="CHECKPOINT",
                   help="act with this checkpoint (file, or the run folder of facefind train / the learner) "
                        "and ignore weights on the bus")
    p.add_argument("--max-episodes", type=cliargs.positive_int, default=None)
    p.add_argument("--buffer-segments", type=cliargs.positive_int, default=d.buffer_segments, metavar="N",
                   help=f"segments kept while the learner is away (a partition, a restart); past it the oldest "
                        f"are dropped and counted (default {d.buffer_segments}; up to 150 kB each)")
    p.add_argument("--evaluate", action="store_true", help="run as the evaluator (greedy, held-out starts)")
    p.add_argument("--eval-every", type=cliargs.positive_int, default=5000,
                   help="evaluator: every this many weights versions")
    p.add_argument("--eval-persons", type=cliargs.persons, default=None,
                   help="evaluator: held-out persons (default: --persons)")
    from facefind_common.envs.augment import augment_arg

    p.add_argument("--augment", type=augment_arg, default=None, metavar="KEY=VALUE,...",
                   help="replay actors: augment states "
                        "(brightness, contrast, noise_std, blur_sigma, shift_pad, mirror)")
    p.add_argument("--randomise", type=rl_args.randomise, default=None, metavar="KEY=VALUE,...",
                   help="sim actors: per-episode domain randomisation (facefind_common/sim/randomise.py)")
    p.add_argument("--eval-variant", type=cliargs.variants, default=None,
                   help="evaluator: capture variant(s) to evaluate on, e.g. 1 (ptz: the paper's test images)")
    p.add_argument("--episodes", type=cliargs.positive_int, default=100, help="evaluator: episodes per evaluation")
    p.add_argument("--best-dir", type=Path, default=None, metavar="DIR",
                   help="evaluator: keep the best-evaluated weights here (facefind up: RUN/checkpoint/best)")
    p.add_argument("--device", default="cpu", help="torch device of the policy: cpu (default), cuda, cuda:N, mps")
    add_progress_flag(p)
    a = p.parse_args(argv)
    from facefind_common.rl.dqn import DeviceUnavailable, resolve_device

    try:
        resolve_device(a.device)
    except DeviceUnavailable as e:
        p.error(f"argument --device: {e}")
    if a.index >= a.n_actors:
        p.error(f"argument --index: {a.index} must lie in 0..{a.n_actors - 1} (--n-actors {a.n_actors})")
    if a.actor_id == "auto":
        from facefind_common.utils.net import socket_hostname

        a.actor_id = socket_hostname()
    try:
        bus.stats_key(a.rig, a.actor_id or "actor-0")
    except ValueError as e:
        p.error(f"argument --id: {e}")
    cfg = ActorConfig(rig=a.rig, actor_id=a.actor_id or ("evaluator" if a.evaluate else f"actor-{a.index}"),
                      env=a.env, dataset=None if a.dataset is None else str(a.dataset), persons=a.persons,
                      connect=tuple(a.connect or ActorConfig.connect), mode=a.mode, index=a.index,
                      n_actors=a.n_actors, epsilon=a.epsilon, seed=a.seed, max_episodes=a.max_episodes,
                      weights=a.weights, progress_every=a.progress_every, device=a.device,
                      buffer_segments=a.buffer_segments)
    return cfg, a


def install_stop_handlers(stop: threading.Event) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
