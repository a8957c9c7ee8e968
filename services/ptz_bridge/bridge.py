"""The PTZ bridge: the paper's MDP on a VISCA camera, as one more actor of the learner (paper section 4.2).

The camera's MDP (`CameraWorld`) and one episode on it (`run_episode`) are facefind_common.camera.world,
shared with `facefind find`; the tests drive them directly. Here:

- `Bridge`: the actor around it (subclass of facefind_common.runtime.actor.Actor: same Policy, epsilon, weights
  subscription, learner-away buffer and keys, component id `bridge`), with the collect loop, the find
  queryable, Stats and the log's progress line; epsilon is capped at BridgeConfig.max_epsilon whatever
  the bus says; `sweep` writes a capture dataset of the grid.
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import msgpack
import numpy as np
import zenoh

from facefind_common import __version__
from facefind_common.camera.frames import NoFrame
from facefind_common.camera.visca import ViscaError
from facefind_common.camera.world import (  # noqa: F401 - StepResult, WorldConfig, sub_grid: re-exported
    CameraStuck,
    CameraWorld,
    Episode,
    Observation,
    StepResult,
    WorldConfig,
    run_episode,
    sub_grid,
)
from facefind_common.core.grid import PoseGrid
from facefind_common.core.mdp import MAX_STEPS
from facefind_common.envs import dataset
from facefind_common.envs.env import is_eval_start
from facefind_common.rl.replay_memory import SegmentBuilder
from facefind_common.runtime.actor import Actor, ActorConfig, epsilon_for
from facefind_common.transport import wire
from facefind_common.transport.keys import find_key  # the find queryable (also imported by tests)

log = logging.getLogger(__name__)

RIG = "ptz"
COMPONENT = "bridge"
PARTS_UNKNOWN = -1  # a real camera does not know which body parts it sees; replay treats -1 as "visible"


def episode_arrays(ep: Episode) -> dict[str, np.ndarray]:
    """The episode's verified steps as Transitions arrays (T+1 frames, poses and faces; T steps)."""
    obs = [ep.start] + [s.obs for s in ep.steps]
    return {
        "frames": np.stack([o.state for o in obs]),
        "poses": np.asarray([o.pose for o in obs], np.float32),
        "faces": np.asarray([o.face() for o in obs], np.float32),
        "actions": np.asarray(ep.actions, np.uint8),
        "rewards": np.asarray([s.reward for s in ep.steps], np.float32),
        "terminated": np.asarray([s.terminated for s in ep.steps], bool),
        "truncated": np.asarray([s.truncated for s in ep.steps], bool),
        "weights_version": np.asarray(ep.versions, np.int64),
    }


# --------------------------------------------------------------------------------------------------- bridge

@dataclass(frozen=True)
class BridgeConfig:
    start_attempts: int = 50  # random start poses tried until one shows no centred face
    recover_backoff_s: float = 1.0  # between recovery attempts after an abort, doubling up to 30 s
    find_max_steps: int = MAX_STEPS  # a find query's default (?max_steps= overrides it)
    timing_window: int = 200  # steps the step-time figures in Stats are taken over
    # The most epsilon the bridge acts with, whatever the weights on the bus carry (the learner's schedule
    # starts at 1.0; a rogue publisher could send anything in [0, 1]). A real camera takes about a second a
    # step and its steps are a small share of the replay: the sim actors do the broad random exploration,
    # the camera's experience is worth more near the policy, and random pans at full speed are what wears a
    # PTZ head and annoys the person in front of it. Higher values are clamped, counted and logged.
    max_epsilon: float = 0.5

    def __post_init__(self):
        if not 0.0 <= self.max_epsilon <= 1.0:
            raise ValueError(f"max_epsilon {self.max_epsilon} is not in [0, 1]")


class Bridge(Actor):
    """The camera as an actor: collect episodes, answer find queries, publish Transitions(real=True)."""

    def __init__(self, cfg: ActorConfig, session, world: CameraWorld, config: BridgeConfig = BridgeConfig()):
        super().__init__(cfg, session, env=world)
        self.world = world
        self.config = config
        # A channel, not a callback: a find runs for seconds and must not hold Zenoh's receive thread.
        self.find_queries = session.declare_queryable(find_key(cfg.rig), zenoh.handlers.FifoChannel(8))
        self.episode_id = 0  # Transitions.episode, aborted episodes included
        self.successes = 0
        self.aborted: collections.Counter[str] = collections.Counter()
        self.finds = 0
        self.recent_finds: collections.deque[bool] = collections.deque(maxlen=100)  # successes, aborts left out
        self.greedy_only = False  # find mode: no epsilon-greedy action is ever taken (the progress line says so)
        self.timing: dict[str, collections.deque] = {
            k: collections.deque(maxlen=config.timing_window) for k in ("step_s", "move_s", "frame_s", "frames")}
        self._last_stats = time.monotonic()
        self._steps_at_stats = 0
        self._recover_backoff = config.recover_backoff_s
        self._failed = False  # the last episode or start was aborted: recover before the next one
        self.epsilon_clamped_actions = 0  # actions chosen with an epsilon cut down to max_epsilon
        self.epsilon_clamped_versions = 0  # weights versions whose epsilon was above it
        self._clamp_logged_version: int | None = None

    # -- acting ------------------------------------------------------------------------------------------------
    def epsilon(self) -> tuple[float, bool]:
        """(the epsilon to act with, whether it was clamped): epsilon_for (--epsilon, or the learner's schedule
        as the weights on the bus carry it) capped at max_epsilon."""
        eps = epsilon_for(self.cfg, self.policy)
        if eps <= self.config.max_epsilon:  # NaN compares False: clamped too
            return eps, False
        return self.config.max_epsilon, True

    def choose_epsilon_greedy(self, obs: Observation) -> tuple[int, int]:
        eps, clamped = self.epsilon()
        if clamped:
            self.epsilon_clamped_actions += 1
            if self._clamp_logged_version != self.policy.version:  # one line per weights version, not per step
                self._clamp_logged_version = self.policy.version
                self.epsilon_clamped_versions += 1
                log.warning("epsilon %.3f (weights version %d, run %s) is above the bridge's ceiling: acting "
                            "with %.3f (--max-epsilon)", epsilon_for(self.cfg, self.policy), self.policy.version,
                            self.policy.run or "-", eps)
        if self.rng.random() < eps:
            return int(self.rng.integers(8)), self.policy.version
        return int(self.policy.act(obs.state[None])[0]), self.policy.version

    def choose_greedy(self, obs: Observation) -> tuple[int, int]:
        return int(self.policy.act(obs.state[None])[0]), self.policy.version

    def between_steps(self) -> bool:
        self.poll_weights()  # act with the newest weights, also within an episode
        self.maybe_publish_stats()
        return not self.stop.is_set()

    def random_start(self) -> Observation | None:
        """A random training-split grid pose where the detector finds no centred face (on a real camera
        there is no segmentation to say whether the person is visible)."""
        grid = self.world.grid
        for _ in range(self.config.start_attempts):
            flat = int(self.rng.integers(grid.size))
            if is_eval_start(flat):  # the evaluator's held-out starts (scene 0 of a capture of this camera)
                continue
            obs = self.world.reset(flat)
            if not obs.success:
                return obs
        self.aborted["no_start"] += 1
        return None

    # -- publishing --------------------------------------------------------------------------------------------
    def record(self, ep: Episode) -> None:
        """Ship the episode's verified steps; EpisodeStats only when it was not aborted."""
        for s in ep.steps:
            if not s.out_of_range:
                self.timing["step_s"].append(s.total_s)
                self.timing["move_s"].append(s.move_s)
                self.timing["frame_s"].append(s.obs.frame_wait_s)
                self.timing["frames"].append(s.obs.frames_waited)
        self.env_steps += len(ep.steps)
        if ep.steps:
            arrays = episode_arrays(ep)
            builder = SegmentBuilder(self.cfg.segment_len)
            builder.start(arrays["frames"][0])
            first = 0
            for i in range(len(ep.steps)):
                seg = builder.step(int(arrays["actions"][i]), float(arrays["rewards"][i]), arrays["frames"][i + 1],
                                   bool(arrays["terminated"][i]), bool(arrays["truncated"][i]),
                                   weights_version=int(arrays["weights_version"][i]))
                if seg is None and i == len(ep.steps) - 1:
                    seg = builder.flush()  # an aborted episode: the verified part, without done flags
                if seg is not None:
                    self.unshipped_steps += len(seg.actions)
                    self.ship(self.transitions_message(seg, first, arrays["poses"][first:i + 2],
                                                       arrays["faces"][first:i + 2]), len(seg.actions))
                    first = i + 1
        if ep.aborted:
            self.aborted[ep.reason] += 1
        else:
            self.episodes += 1
            self.successes += ep.outcome == "success"
            self.recent_success.append(ep.outcome == "success")
            self.pub_episodes.put(wire.EpisodeStats(
                rig=self.cfg.rig, actor=self.cfg.actor_id, episode=self.episode_id, steps=len(ep.steps),
                episode_return=ep.episode_return, success=ep.outcome == "success",
                epsilon=self.epsilon()[0], weights_version=self.policy.version,
                start_pose=ep.start.pose, env_steps_per_s=len(ep.steps) / max(ep.wall_s, 1e-9),
                real=True).encode())
        self.episode_id += 1

    def transitions_message(self, seg, first_step: int, poses: np.ndarray, faces: np.ndarray) -> bytes:
        return wire.Transitions(
            rig=self.cfg.rig, actor=self.cfg.actor_id, run=self.policy.run, episode=self.episode_id,
            first_step=first_step, frames=seg.frames, actions=seg.actions.astype(np.uint8), rewards=seg.rewards,
            terminated=seg.terminated, truncated=seg.truncated, weights_version=seg.weights_version,
            poses=poses, faces=faces, real=True).encode()

    def stats(self, rate: float) -> dict:
        out = super().stats(rate)
        cam = self.world.camera.stats
        eps, _ = self.epsilon()
        out.update({
            "epsilon": eps, "epsilon_asked": epsilon_for(self.cfg, self.policy), "max_epsilon": self.config.max_epsilon,
            "epsilon_clamped_actions": self.epsilon_clamped_actions,
            "epsilon_clamped_versions": self.epsilon_clamped_versions,
            "real": True, "successes": self.successes, "aborted_episodes": sum(self.aborted.values()),
            **{f"aborted/{k}": v for k, v in sorted(self.aborted.items())},
            **{f"world/{k}": v for k, v in sorted(self.world.counters.items())},
            "find_queries": self.finds, "camera_ok": self.world.flat is not None,
            "visca/commands": cam.commands, "visca/timeouts": cam.timeouts, "visca/retransmits": cam.retransmits,
            "visca/reconnects": cam.reconnects, "visca/malformed": cam.malformed,
            "video/frames": self.world.grabber.count, "video/opens": self.world.grabber.opens,
            "video/read_failures": self.world.grabber.read_failures,
        })
        for key, values in self.timing.items():
            if values:
                arr = np.asarray(values, float)
                scale, unit = (1000.0, "_ms") if key.endswith("_s") else (1.0, "")
                name = key[:-2] if key.endswith("_s") else "frames_after_move"
                out[f"{name}{unit}/mean"] = float(arr.mean() * scale)
                out[f"{name}{unit}/p50"] = float(np.percentile(arr, 50) * scale)
                out[f"{name}{unit}/p95"] = float(np.percentile(arr, 95) * scale)
                out[f"{name}{unit}/max"] = float(arr.max() * scale)
        return out

    def maybe_publish_stats(self, force: bool = False) -> None:
        """Stats on the bus every stats_every_s, and the log's progress line every progress_every s."""
        now = time.monotonic()
        if force or now - self._last_stats >= self.cfg.stats_every_s:
            rate = (self.env_steps - self._steps_at_stats) / max(now - self._last_stats, 1e-9)
            self.pub_stats.put(wire.Stats(component=self.cfg.actor_id, values=self.stats(rate)).encode())
            self._last_stats, self._steps_at_stats = now, self.env_steps
        if self.progress.due(now):
            self.progress.emit(**self.progress_figures(now))

    def progress_figures(self, now: float | None = None) -> dict:
        """The actor's figures (env steps/s, episodes, success of the last 100, epsilon, weights, staleness
        against the learner's updates when its Stats reach us), with the bridge's epsilon and camera pose."""
        for msg in self.learner_stats.drain():  # the bridge takes no ingest credit: only `updates` is read
            if isinstance(msg.values.get("updates"), int | float):
                self.learner_updates = int(msg.values["updates"])
        out = super().progress_figures(now)
        eps, clamped = self.epsilon()
        out["epsilon"] = "greedy" if self.greedy_only else eps
        if not self.greedy_only and (clamped or self.epsilon_clamped_actions):
            out["epsilon_clamped"] = self.epsilon_clamped_actions
        if self.aborted:
            out["aborted"] = sum(self.aborted.values())
        if self.finds:
            out["finds"] = self.finds
            out["find_success_100"] = float(np.mean(self.recent_finds)) if self.recent_finds else float("nan")
        obs = self.world.obs
        out["pan"], out["tilt"] = ("-", "-") if obs is None else obs.units  # VISCA units, as the camera said
        return out

    # -- find --------------------------------------------------------------------------------------------------
    def find(self, max_steps: int | None = None) -> dict:
        """One greedy episode from the grid pose nearest to where the camera points now (CameraWorld.start_here:
        asked with the position inquiry at every find, so a move by another controller, the remote or an
        operator counts); the reply as a dict. Poses: `*_pose` in the MDP's radians (pan + turns left, as in
        the sim), `*_pose_units` in VISCA units as the camera reported them; `located_pose_units` is where
        the camera pointed when the query came, `moved_to_grid` whether a move to the grid came first (the
        steps are counted from the start pose either way)."""
        self.finds += 1
        world = self.world
        saved = world.config
        try:
            world.config = dataclasses.replace(saved, max_steps=max_steps or self.config.find_max_steps)
            start, located, moved = world.start_here()
            if start.success:
                ep = Episode(start, outcome="success", reason="already_centred")
            else:
                ep = run_episode(world, self.choose_greedy, start, lambda: not self.stop.is_set())
        except CameraStuck as e:
            return {"success": False, "outcome": "aborted", "reason": e.reason, "error": str(e), "steps": 0,
                    "weights_version": self.policy.version}
        finally:
            world.config = saved
        self.recent_finds.append(ep.outcome == "success")
        final = ep.final
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(final.frame.rgb, cv2.COLOR_RGB2BGR))
        return {
            "success": ep.outcome == "success", "outcome": ep.outcome, "reason": ep.reason, "steps": len(ep.steps),
            "return": ep.episode_return, "actions": ep.actions,
            "located_pose_units": list(located), "moved_to_grid": moved,
            "start_pose": list(start.pose), "start_pose_units": list(start.units),
            "start_index": list(world.grid.unflat(start.flat)),
            "final_pose": list(final.pose), "final_pose_units": list(final.units),
            "final_index": list(world.grid.unflat(final.flat)),
            "ratio": final.ratio, "face_box": None if final.box is None else list(final.box),
            "weights_version": self.policy.version, "jpeg": jpeg.tobytes() if ok else b"",
        }

    def answer(self, query) -> None:
        """Run a find for one query and reply: msgpack map, or JSON with ?format=json (jpeg as base64)."""
        with query:
            params = query.parameters
            fmt = params.get("format") or "msgpack"
            try:
                max_steps = params.get("max_steps")
                max_steps = None if max_steps is None else int(max_steps)
                if fmt not in ("msgpack", "json") or (max_steps is not None and not 1 <= max_steps <= 1000):
                    raise ValueError
            except ValueError:
                query.reply_err(b"parameters: format=msgpack|json, max_steps=1..1000")
                return
            result = self.find(max_steps)
            if fmt == "json":
                payload = json.dumps({**result, "jpeg": base64.b64encode(result.get("jpeg", b"")).decode()}).encode()
            else:
                payload = msgpack.packb(result, use_bin_type=True)
            query.reply(find_key(self.cfg.rig), payload)

    def serve_queries(self) -> int:
        n = 0
        while (query := self.find_queries.try_recv()) is not None:
            self.answer(query)
            n += 1
        return n

    # -- loops -------------------------------------------------------------------------------------------------
    def recover(self) -> bool:
        """After an abort: reconnect the camera and the video. False (after a pause) while they stay down."""
        try:
            self.world.reconnect()
            self.world.grabber.next_frame(-1, self.world.config.fresh.timeout_s, time.monotonic())
            self._recover_backoff = self.config.recover_backoff_s
            return True
        except (CameraStuck, NoFrame, ViscaError) as e:
            log.warning("camera still unusable: %s; next try in %.1f s", e, self._recover_backoff)
            self.stop.wait(self._recover_backoff)
            self._recover_backoff = min(2 * self._recover_backoff, 30.0)
            return False

    def run(self) -> None:
        """Collect mode: epsilon-greedy episodes from random starts, shipped like an actor's."""
        while not self.stop.is_set():
            self.poll_weights()
            self.handle_control()
            self.serve_queries()
            self.maybe_publish_stats()
            if self.cfg.max_episodes is not None and self.episode_id >= self.cfg.max_episodes:
                break
            if self._failed and not self.recover():
                continue
            try:
                start = self.random_start()
            except CameraStuck as e:
                log.warning("start pose: %s", e)
                self.aborted[e.reason] += 1
                self._failed = True
                continue
            if start is None:
                continue
            episode = run_episode(self.world, self.choose_epsilon_greedy, start, self.between_steps)
            self._failed = episode.aborted
            self.record(episode)
        self.maybe_publish_stats(force=True)

    def run_find(self) -> None:
        """Find mode: answer find queries until stopped."""
        self.greedy_only = True
        while not self.stop.is_set():
            self.poll_weights()
            self.handle_control()
            if self.serve_queries() == 0:
                self.stop.wait(0.02)
            self.maybe_publish_stats()
        self.maybe_publish_stats(force=True)

    def close(self) -> None:
        self.find_queries.undeclare()
        super().close()


# ---------------------------------------------------------------------------------------------------- sweep

def serpentine(grid: PoseGrid) -> Iterator[int]:
    """Flat indices pan-major, tilt running up and down alternately: every move is one grid step."""
    n_pan, n_tilt = grid.shape
    for i in range(n_pan):
        for j in (range(n_tilt) if i % 2 == 0 else reversed(range(n_tilt))):
            yield grid.flat((i, j))


def sweep(world: CameraWorld, out: Path, *, camera_info: dict, person: int = -1, variant: int = 0,
          jpeg: bool = False, progress: bool = True, retries: int = 3) -> Path:
    """Traverse the world's grid and write a capture dataset (facefind_common.envs.dataset) that
    make_replay_env loads. Parts are unknown on a camera (PARTS_UNKNOWN). Absolute moves only."""
    from tqdm import tqdm

    from facefind_common.sim.persons import PARTS

    grid = world.grid
    params = {"rig": RIG, "source": "visca", "grid": grid.to_dict(), "person": person, "variant": variant,
              "detector": world.config.detector.to_dict(), "camera": camera_info, "jpeg": jpeg,
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    meta = {
        "format_version": dataset.FORMAT_VERSION, "facefind_version": __version__, "rig": RIG,
        "grid": grid.to_dict(), "scenes": [{"person": person, "variant": variant}], "persons": {},
        "parts": list(PARTS), "parts_known": False, "detector": world.config.detector.to_dict(),
        "camera": camera_info, "params": params, "params_hash": dataset.params_hash(params),
    }

    def records():
        bar = tqdm(total=grid.size, desc="sweep ptz", unit="pose", disable=not progress)
        try:
            for flat in serpentine(grid):
                for attempt in range(retries + 1):
                    try:
                        obs = world.reset(flat)
                        break
                    except CameraStuck as e:
                        if attempt == retries:
                            raise
                        log.warning("sweep at pose %d: %s; retrying", flat, e)
                        world.reconnect()
                rec = {"scene": 0, "index": flat, "pose": list(obs.pose), "units": list(obs.units),
                       "state": obs.state.tobytes(), "ratio": obs.ratio,
                       "box": None if obs.box is None else list(obs.box), "parts": PARTS_UNKNOWN}
                if jpeg:
                    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(obs.frame.rgb, cv2.COLOR_RGB2BGR),
                                           [cv2.IMWRITE_JPEG_QUALITY, 90])
                    rec["jpeg"] = buf.tobytes()
                yield rec
                bar.update(1)
        finally:
            bar.close()

    return dataset.write_capture(Path(out), meta, records(), total=grid.size)
