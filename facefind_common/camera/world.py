"""The paper's MDP on a VISCA camera and its video (paper section 4.2), with the sim's code.

`CameraWorld`: a pose is a grid index of grid.ptz_grid; Table 1's actions are whole grid steps, i.e. 32 / 128
VISCA units on the default grid; the frame becomes the state with mdp.to_state and the reward comes from the
same FaceDetector and mdp.reward. Rules that hold whatever the policy says:
  * a move that would leave the grid (= the paper's soft limits) is out of range: reward -1, the episode
    ends and NO command is sent;
  * every move is checked with the position inquiry; a pose counts as reached within `tolerance_units`;
    a timeout, error or wrong pose is retried with an absolute move (idempotent, unlike a relative one),
    a dropped link is reconnected; when that fails the world raises CameraStuck;
  * the observation is a frame that arrived after the move completed (frames.fresh_frame), never a
    buffered one; a video that stalls or freezes raises CameraStuck too;
  * `start_here` starts an episode where the camera points (position inquiry, nearest grid pose), moving
    it only when it is off the grid by more than the tolerance.
`run_episode`: one episode with any action chooser. A CameraStuck ends it as "aborted": the verified steps
are kept, the unreached one is dropped, and it is neither a success nor a failure of the policy.

The PTZ bridge (services/ptz_bridge) and `facefind find` (ops/find.py) both drive a camera through these.
Pan sign: the MDP's pose is the sim's (pan + turns left, sim/rigs.py); VISCA pans right for +. The world
maps pose pan q to VISCA units pan_sign * q (default -1), so sim and camera experience mean the same.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from facefind_common.camera.driver import CameraBusy, CameraTimeout, LinkDown, OutOfRange, PTZCamera
from facefind_common.camera.frames import Frame, FreshConfig, FrozenVideo, Grabber, NoFrame, fresh_frame
from facefind_common.camera.visca import PAPER_LIMITS, CameraError, ViscaError, ptz_action_units
from facefind_common.core.grid import Axis, PoseGrid, ptz_grid
from facefind_common.core.mdp import MAX_STEPS, TAU, DetectorConfig, FaceDetector, reward, to_state

log = logging.getLogger(__name__)


class CameraStuck(Exception):
    """The camera or its video did not do what the episode needs; the episode ends as aborted."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason  # a Stats key chunk: camera_timeout, link_down, not_reached, frozen_video, ...


@dataclass(frozen=True)
class WorldConfig:
    fine_tilt: bool = False  # the paper's 13pi/8748 tilt step (moves are then absolute, to rounded units)
    pan_sign: int = -1  # VISCA pan units per MDP pan unit (see module doc)
    tilt_sign: int = 1
    tolerance_units: int = 2  # a pose is reached when the inquiry is this close on both axes
    move_retries: int = 2  # absolute re-sends after a failed or short move
    reconnect_tries: int = 3
    reconnect_backoff_s: float = 0.2  # doubling
    video_retries: int = 1  # reopen the video and wait again this often before giving up
    speed: int | None = None  # VISCA speed byte for both axes; None: the model's fastest
    max_steps: int = MAX_STEPS
    tau: float = TAU
    fresh: FreshConfig = field(default_factory=FreshConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)


@dataclass(eq=False)
class Observation:
    """What the camera shows at a verified grid pose."""

    flat: int
    pose: tuple[float, ...]  # MDP pose (pan, tilt) rad, the grid's values
    units: tuple[int, int]  # where the camera said it was (VISCA units)
    frame: Frame
    state: np.ndarray  # 84x84 uint8
    ratio: float | None
    box: tuple[int, int, int, int] | None
    success: bool
    frames_waited: int = 0  # frames that arrived after the move completed, up to this one
    frame_wait_s: float = 0.0

    def face(self) -> tuple[float, float, float, float]:
        """The face box normalised to the frame (x, y, w, h in [0, 1]), NaN when there is none."""
        if self.box is None:
            return (math.nan,) * 4
        h, w = self.frame.rgb.shape[:2]
        x, y, bw, bh = self.box
        return tuple(float(min(max(v, 0.0), 1.0)) for v in (x / w, y / h, bw / w, bh / h))


@dataclass(eq=False)
class StepResult:
    obs: Observation
    reward: float
    terminated: bool
    truncated: bool
    out_of_range: bool
    move_s: float = 0.0  # command -> pose verified
    total_s: float = 0.0  # command -> observation ready (move, fresh frame, detection)


def sub_grid(grid: PoseGrid, pan: slice | None = None, tilt: slice | None = None) -> PoseGrid:
    """The part of `grid` in index slices pan x tilt, as a grid of its own (same steps, so actions fit)."""
    axes = []
    for axis, sl in zip(grid.axes, (pan, tilt), strict=True):
        idx = range(axis.count)[sl or slice(None)]
        if len(idx) == 0 or idx.step != 1:
            raise ValueError(f"slice {sl} of axis {axis.name} ({axis.count} values) is empty or strided")
        axes.append(Axis(axis.name, float(axis.start + axis.step * idx.start), axis.step, len(idx), axis.unit))
    return PoseGrid(grid.rig, tuple(axes))


class CameraWorld:
    """The MDP on a VISCA camera and its video. Blocking; one control loop."""

    def __init__(self, camera: PTZCamera, grabber: Grabber, config: WorldConfig = WorldConfig(),
                 grid: PoseGrid | None = None):
        self.camera, self.grabber, self.config = camera, grabber, config
        self.model = camera.model
        self.grid = grid or ptz_grid(config.fine_tilt)
        self.table = self.grid.neighbour_table(self.grid.action_steps()).tolist()
        self.poses = [tuple(self.grid.pose(self.grid.unflat(i)).values()) for i in range(self.grid.size)]
        m, sp, st = self.model, config.pan_sign, config.tilt_sign
        self.units = [(m.rad_to_units(sp * p), m.rad_to_units(st * t)) for p, t in self.poses]
        outside = [u for u in self.units if not PAPER_LIMITS.contains(m, *u)]
        if outside:
            raise ValueError(f"{len(outside)} grid poses (e.g. {outside[0]} units) leave the paper's soft limits")
        self.detector = FaceDetector(config.detector)
        self.flat: int | None = None  # the verified pose; None when unknown (start, after a failure)
        self.obs: Observation | None = None
        self.t = 0
        self.counters: collections.Counter[str] = collections.Counter()

    @property
    def action_units(self) -> tuple[tuple[int, int], ...]:
        """Table 1 in VISCA units as this world sends them (32 / 128 units on the default grid)."""
        return tuple((self.config.pan_sign * dp, self.config.tilt_sign * dt)
                     for dp, dt in ptz_action_units(self.model))

    # -- camera ------------------------------------------------------------------------------------------------
    def _reached(self, pos: tuple[int, int], target: tuple[int, int]) -> bool:
        tol = self.config.tolerance_units
        return abs(pos[0] - target[0]) <= tol and abs(pos[1] - target[1]) <= tol

    def reconnect(self) -> None:
        """Reopen the VISCA link (bounded tries); CameraStuck('link_down') when it stays down."""
        backoff = self.config.reconnect_backoff_s
        for attempt in range(self.config.reconnect_tries):
            try:
                self.camera.reconnect()
                self.counters["reconnects"] += 1
                return
            except ViscaError as e:
                log.warning("reconnect %d/%d failed: %s", attempt + 1, self.config.reconnect_tries, e)
                time.sleep(backoff)
                backoff *= 2
        raise CameraStuck("link_down", f"{self.camera.transport.name} stayed down after "
                                       f"{self.config.reconnect_tries} reconnects")

    def _position(self) -> tuple[int, int] | None:
        """The reported position, or None when the camera does not answer (a dead link is reconnected)."""
        for _ in range(2):
            try:
                return self.camera.position_units()
            except LinkDown:
                self.reconnect()
            except ViscaError:
                return None
        return None

    def _move(self, target: tuple[int, int], relative: bool) -> tuple[float, tuple[int, int]]:
        """Drive the camera to `target` units and verify it; returns (completion time, reported position)."""
        speed = self.config.speed
        problem = "no attempt"
        reason = "not_reached"
        for attempt in range(1 + self.config.move_retries):
            try:
                if attempt == 0 and relative and self.flat is not None:
                    here = self.obs.units
                    self.camera.relative_units(target[0] - here[0], target[1] - here[1], speed)
                else:
                    self.camera.absolute_units(*target, speed)
                done = time.monotonic()
                pos = self.camera.position_units()
                if self._reached(pos, target):
                    return done, pos
                problem, reason = f"camera at {pos}, commanded {target}", "not_reached"
                self.counters["not_reached"] += 1
            except OutOfRange:
                raise  # a grid pose outside the soft limits is a configuration error, not a camera fault
            except LinkDown as e:
                problem, reason = str(e), "link_down"
                self.counters["link_down"] += 1
                self.reconnect()
            except (CameraTimeout, CameraError, ViscaError) as e:
                reason = ("camera_busy" if isinstance(e, CameraBusy) else
                          "camera_timeout" if isinstance(e, CameraTimeout) else "camera_error")
                problem = str(e)
                self.counters[reason] += 1
                # The move may have run although its reply was lost: the inquiry says.
                pos = self._position()
                if pos is not None and self._reached(pos, target):
                    return time.monotonic(), pos
            if attempt < self.config.move_retries:
                self.counters["move_retries"] += 1
            log.info("move to %s, attempt %d: %s", target, attempt + 1, problem)
        raise CameraStuck(reason, f"could not reach {target} units in {1 + self.config.move_retries} "
                                  f"attempts ({problem})")

    # -- video -------------------------------------------------------------------------------------------------
    def _fresh(self, completed_at: float, before: Frame | None):
        for attempt in range(1 + self.config.video_retries):
            try:
                return fresh_frame(self.grabber, completed_at, before, self.config.fresh)
            except (NoFrame, FrozenVideo) as e:
                reason = "frozen_video" if isinstance(e, FrozenVideo) else "no_video"
                self.counters[reason] += 1
                log.warning("video: %s (attempt %d)", e, attempt + 1)
                if attempt == self.config.video_retries:
                    raise CameraStuck(reason, str(e)) from e
                self.grabber.reopen()
                self.counters["video_reopens"] += 1
                completed_at = time.monotonic()  # whatever the reopened stream shows is after the move

    def _observe(self, flat: int, units: tuple[int, int], completed_at: float, before: Frame | None) -> Observation:
        fresh = self._fresh(completed_at, before)
        rgb = fresh.frame.rgb
        det = self.detector.detect(rgb)
        ratio = None if det is None else det.ratio
        self.flat = flat
        self.obs = Observation(flat, self.poses[flat], units, fresh.frame, to_state(rgb), ratio,
                               None if det is None else det.box, ratio is not None and ratio <= self.config.tau,
                               fresh.frames_waited, fresh.wait_s)
        return self.obs

    def _go(self, flat: int, relative: bool) -> tuple[Observation, float]:
        # The newest frame before the command: a frozen video repeats it (the observation's frame may be
        # older, and with sensor noise no two frames are alike). No check when the pose stays the same or
        # the camera's pose is unknown (it may already be there).
        before = self.grabber.latest() if self.obs is not None and self.obs.flat != flat else None
        try:
            done, pos = self._move(self.units[flat], relative)
            moved_at = time.monotonic()
            return self._observe(flat, pos, done, before), moved_at
        except CameraStuck:
            self.flat, self.obs = None, None  # the pose is unknown now
            raise

    # -- the MDP -----------------------------------------------------------------------------------------------
    def reset(self, flat: int) -> Observation:
        """Start an episode at grid pose `flat` (absolute move, verified, fresh frame)."""
        self.t = 0
        return self._go(flat, relative=False)[0]

    def nearest(self, units: tuple[int, int]) -> int:
        """The grid pose nearest to a camera position in VISCA units."""
        d = [(u[0] - units[0]) ** 2 + (u[1] - units[1]) ** 2 for u in self.units]
        return int(np.argmin(d))

    def _inquire(self) -> tuple[int, int]:
        pos = self._position()
        if pos is None:
            raise CameraStuck("camera_timeout", "no answer to the position inquiry")
        return pos

    def start_here(self) -> tuple[Observation, tuple[int, int], bool]:
        """Start an episode where the camera points, whoever pointed it there: the position inquiry says
        where that is, and the episode starts at the nearest grid pose. The camera is not moved when it is
        within tolerance_units of that pose (the frame is one that arrived after the inquiry, and a second
        inquiry after it checks that the camera did not move meanwhile); otherwise, or when it was moving,
        an absolute move takes it there first. Returns (observation, the inquired units, moved to the grid)."""
        self.t = 0
        pos = self._inquire()
        flat = self.nearest(pos)
        if self._reached(pos, self.units[flat]):
            try:
                obs = self._observe(flat, pos, time.monotonic(), None)
                after = self._inquire()
            except CameraStuck:
                self.flat, self.obs = None, None
                raise
            if self._reached(after, self.units[flat]):
                return obs, pos, False
            self.counters["moved_while_located"] += 1
            flat = self.nearest(after)  # someone else is moving it: take it to the grid from where it is now
        self.counters["moves_to_grid"] += 1
        return self._go(flat, relative=False)[0], pos, True

    def step(self, action: int) -> StepResult:
        """Table 1 action `action` from the current pose; CameraStuck if the camera fails."""
        if self.flat is None or self.obs is None:
            raise RuntimeError("step() before reset(): the pose is unknown")
        t0 = time.monotonic()
        self.t += 1
        nxt = self.table[self.flat][int(action)]
        if nxt < 0:  # would leave the soft limits: nothing is sent
            self.counters["out_of_range"] += 1
            return StepResult(self.obs, reward(None, True, self.config.tau), True, False, True)
        obs, moved_at = self._go(nxt, relative=True)
        r = reward(obs.ratio, False, self.config.tau)
        terminated = obs.success
        truncated = not terminated and self.t >= self.config.max_steps
        now = time.monotonic()
        return StepResult(obs, r, terminated, truncated, False, moved_at - t0, now - t0)

    def close(self) -> None:
        self.grabber.close()
        self.camera.close()


# ------------------------------------------------------------------------------------------------- episodes

Chooser = Callable[[Observation], tuple[int, int]]  # obs -> (action, weights version it was chosen with)


@dataclass(eq=False)
class Episode:
    start: Observation
    steps: list[StepResult] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    versions: list[int] = field(default_factory=list)
    outcome: str = "running"  # success | failure | aborted
    reason: str = ""  # success | out_of_range | max_steps | an abort reason
    wall_s: float = 0.0

    @property
    def final(self) -> Observation:
        return self.steps[-1].obs if self.steps else self.start

    @property
    def episode_return(self) -> float:
        return float(sum(s.reward for s in self.steps))

    @property
    def aborted(self) -> bool:
        return self.outcome == "aborted"


def run_episode(world: CameraWorld, choose: Chooser, start: Observation,
                between_steps: Callable[[], bool] | None = None,
                on_step: Callable[[int, StepResult], None] | None = None) -> Episode:
    """Step `world` from `start` until the episode ends. `between_steps()` returning False stops it (aborted,
    reason 'stopped'). A CameraStuck aborts it; the steps that were verified stay in the episode.
    `on_step(action, step)` sees every step as it is taken (`facefind find` prints it)."""
    ep = Episode(start)
    t0 = time.monotonic()
    obs = start
    try:
        while True:
            action, version = choose(obs)
            step = world.step(action)
            ep.steps.append(step)
            ep.actions.append(int(action))
            ep.versions.append(int(version))
            obs = step.obs
            if on_step is not None:
                on_step(int(action), step)
            if step.terminated or step.truncated:
                ep.outcome = "success" if step.obs.success and not step.out_of_range else "failure"
                ep.reason = ("success" if ep.outcome == "success" else
                             "out_of_range" if step.out_of_range else "max_steps")
                break
            if between_steps is not None and not between_steps():
                ep.outcome, ep.reason = "aborted", "stopped"
                break
    except CameraStuck as e:
        log.warning("episode aborted: %s", e)
        ep.outcome, ep.reason = "aborted", e.reason
    ep.wall_s = time.monotonic() - t0
    return ep
