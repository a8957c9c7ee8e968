"""Gymnasium environments of the paper's MDP, for both rigs: live sim (renders) and replay (a capture).

Both move on the rig's pose grid with Table 1's actions as whole grid steps, and share one step function,
so an episode from the same pose is the same in both. The difference is where observations come from:

- `ReplayWorld`: a capture dataset, every pose pre-rendered (fast: the learner's bottleneck stays the DQN);
- `LiveWorld`: pybullet renders plus the Haar detector on demand, cached by pose.

A start id is ``scene * grid.size + flat_pose``. Starts follow the paper: a pose where some part of the
person is visible and the face is not yet centred. Every fifth start id (by a fixed hash) is held out for
evaluation, so training and evaluation starts never overlap; both envs use the same split.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from facefind_common.core import oracle
from facefind_common.core.grid import PoseGrid, SnapError, grid_for
from facefind_common.core.mdp import (
    MAX_STEPS,
    N_ACTIONS,
    REWARD_OUT_OF_RANGE,
    REWARD_STEP,
    REWARD_SUCCESS,
    STATE_SIZE,
    TAU,
    DetectorConfig,
    FaceDetector,
    to_state,
)
from facefind_common.envs import dataset as ds

EVAL_MODULUS = 5  # one start in five is held out for evaluation


def is_eval_start(start_id: np.ndarray | int) -> np.ndarray | bool:
    # Knuth multiplicative hash: spreads the held-out starts over the grid instead of taking one region.
    return ((np.asarray(start_id, dtype=np.uint64) * np.uint64(2654435761)) >> np.uint64(8)) % EVAL_MODULUS == 0


class ReplayWorld:
    """Observations from a capture dataset."""

    def __init__(self, data: ds.CaptureData, tau: float = TAU, scenes: list[int] | None = None):
        grid = data.grid
        try:
            self.steps = grid.action_steps()
        except SnapError as e:
            raise ds.DatasetError(f"{data.path}: {e}") from e
        keep = list(range(data.n_scenes)) if scenes is None else list(scenes)
        self.data = data
        self.grid = grid
        self.scenes = [data.meta["scenes"][s] for s in keep]
        self.table = grid.neighbour_table(self.steps)
        self.states = data.states[keep]
        self.ratio = data.ratio[keep]
        self.boxes = data.boxes[keep]
        self.parts = data.parts[keep]
        cam = data.meta.get("camera", {})
        self.frame_size = (cam.get("width"), cam.get("height"))  # pixels the boxes are in; None if not recorded
        with np.errstate(invalid="ignore"):
            self.success = self.ratio <= tau
        self.dist = np.stack([oracle.distances(self.table, self.success[s]) for s in range(len(keep))])

    @property
    def n_scenes(self) -> int:
        return len(self.scenes)

    def start_ids(self, split: str) -> np.ndarray:
        valid = (self.parts != 0) & ~self.success & (self.dist > 0)  # visible, not centred, reachable
        ids = np.flatnonzero(valid.reshape(-1))
        held = is_eval_start(ids)
        return ids[held] if split == "eval" else ids[~held]

    def observe(self, scene: int, flat: int):
        r = float(self.ratio[scene, flat])
        box = tuple(int(v) for v in self.boxes[scene, flat]) if np.isfinite(r) else None
        return self.states[scene, flat], (r if box else None), int(self.parts[scene, flat]), box


class LiveWorld:
    """Observations rendered by the pybullet rig on demand and cached by pose."""

    def __init__(self, rig: str, persons: tuple[int, ...] = (0,), variant: int = 0, tau: float = TAU,
                 detector: DetectorConfig | None = None, fine_tilt: bool = False,
                 width: int | None = None, height: int | None = None, cache_size: int = 200_000,
                 randomise=None, seed: int = 0):
        self.rig_name = rig
        # Domain randomisation (sim/randomise.py): a fresh draw per scene every episode (new_episode).
        self.randomise = randomise if randomise is not None and randomise.active else None
        self._draws: dict[int, object] = {}
        self._rng = np.random.default_rng(seed)
        self.grid = grid_for(rig, fine_tilt)
        self.steps = self.grid.action_steps()
        self.table = self.grid.neighbour_table(self.steps)
        self.scenes = [{"person": p, "variant": variant} for p in persons]
        self.tau = tau
        self.detector = FaceDetector(detector)
        self._size = (width, height)
        self._rigs: dict[int, object] = {}
        self._cache: dict[tuple[int, int], tuple] = {}
        self._cache_size = cache_size
        self.renders = 0
        self.frame_size: tuple[int | None, int | None] = (None, None)  # known after the first render
        self.dist = None  # unknown without rendering the whole grid

    @property
    def n_scenes(self) -> int:
        return len(self.scenes)

    def rig(self, scene: int):
        if scene not in self._rigs:
            from facefind_common import sim

            s = self.scenes[scene]
            draw = self.draw(scene) if self.randomise is not None and self.randomise.changes_scene else None
            self._rigs[scene] = sim.make_rig(self.rig_name, s["person"], s["variant"], *self._size, draw=draw)
        return self._rigs[scene]

    def draw(self, scene: int):
        """This episode's randomisation of a scene (drawn on first use)."""
        from facefind_common.sim.randomise import scene_draw

        if scene not in self._draws:
            self._draws[scene] = scene_draw(self.randomise, self._rng)
        return self._draws[scene]

    def new_episode(self) -> None:
        """Forget the draws (and what was rendered with them): the next episode sees a new room and camera.
        A no-op without randomisation, so the fixed scenes keep their render cache."""
        if self.randomise is None:
            return
        self._draws.clear()
        self._cache.clear()
        if self.randomise.changes_scene:
            for r in self._rigs.values():
                r.close()
            self._rigs.clear()

    def observe(self, scene: int, flat: int):
        key = (scene, flat)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        frame = self.rig(scene).render(self.grid.pose(self.grid.unflat(flat)))
        self.renders += 1
        rgb = frame.rgb
        if self.randomise is not None:  # the camera's side: exposure, gamma, blur, noise, JPEG
            from facefind_common.sim.randomise import apply_image

            rgb = apply_image(rgb, self.draw(scene), self._rng)
        self.frame_size = (rgb.shape[1], rgb.shape[0])
        det = self.detector.detect(rgb)
        out = (to_state(rgb), None if det is None else det.ratio, int(frame.parts),
               None if det is None else det.box)
        if len(self._cache) >= self._cache_size:
            self._cache.clear()  # simple bound; a full grid of all scenes fits well below it
        self._cache[key] = out
        return out

    def is_success(self, scene: int, flat: int) -> bool:
        ratio = self.observe(scene, flat)[1]
        return ratio is not None and ratio <= self.tau

    def close(self):
        for r in self._rigs.values():
            r.close()
        self._rigs.clear()


class FaceFindEnv(gym.Env):
    """The MDP of paper section 2 on a pose grid. Observation: 84x84 grayscale uint8; 8 actions (Table 1)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, world: ReplayWorld | LiveWorld, *, max_steps: int = MAX_STEPS, tau: float = TAU,
                 channel_first: bool = False, render_mode: str | None = None):
        self.world = world
        self.grid: PoseGrid = world.grid
        self.max_steps = max_steps
        self.tau = tau
        self.render_mode = render_mode
        self.channel_first = channel_first
        shape = (1, STATE_SIZE, STATE_SIZE) if channel_first else (STATE_SIZE, STATE_SIZE, 1)
        self.observation_space = gym.spaces.Box(0, 255, shape, np.uint8)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        # Hot-path tables as Python lists: indexing a list is several times faster than a numpy scalar.
        self._table = world.table.tolist()
        self._poses = [tuple(self.grid.pose(self.grid.unflat(i)).values()) for i in range(self.grid.size)]
        self._replay = isinstance(world, ReplayWorld)
        if self._replay:
            n = world.states.shape[0]
            obs = world.states.reshape((n, self.grid.size, *shape))
            self._obs = [list(obs[s]) for s in range(n)]  # per-pose views; copied on return
            self._succ = world.success.tolist()
            self._parts = world.parts.tolist()
            self._ratio = [[None if r != r else r for r in row] for row in world.ratio.tolist()]
            self._box = [[tuple(b) if b[0] >= 0 else None for b in scene] for scene in world.boxes.tolist()]
        self._n = self.grid.size
        self._train_ids: np.ndarray | None = None
        self.scene = 0
        self.flat = 0
        self.t = 0

    # -- the env contract shared with the DQN code --------------------------------------------------------
    def start_ids(self, split: str = "train") -> np.ndarray:
        if not self._replay:
            raise NotImplementedError("a live env draws its starts at reset; use a capture for fixed start sets")
        return self.world.start_ids(split)

    def oracle_steps(self, start_id: int) -> int:
        if self.world.dist is None:
            return oracle.UNREACHABLE
        s, f = divmod(int(start_id), self.grid.size)
        return int(self.world.dist[s, f])

    # -- gymnasium ------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "start" in options:
            self.scene, self.flat = divmod(int(options["start"]), self.grid.size)
        elif self._replay:
            ids = self._train_starts()
            self.scene, self.flat = divmod(int(ids[self.np_random.integers(len(ids))]), self._n)
        else:
            self.world.new_episode()
            self.scene, self.flat = self._sample_live_start(options.get("split", "train"))
        self.t = 0
        return self._observation(), self._info(False)

    def step(self, action):
        a = int(action)
        nxt = self._table[self.flat][a]
        self.t += 1
        if nxt < 0:  # would leave the rig's range: the camera does not move and the episode ends
            r, terminated, out = REWARD_OUT_OF_RANGE, True, True
        else:
            self.flat = nxt
            out = False
            success = self._succ[self.scene][nxt] if self._replay else self.world.is_success(self.scene, nxt)
            r, terminated = (REWARD_SUCCESS, True) if success else (REWARD_STEP, False)
        truncated = not terminated and self.t >= self.max_steps
        return self._observation(), r, terminated, truncated, self._info(out)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if not self._replay:
            return self.world.rig(self.scene).render(self.grid.pose(self.grid.unflat(self.flat))).rgb
        state = self.world.states[self.scene, self.flat]
        return np.repeat(state[:, :, None], 3, axis=2)

    def close(self):
        if not self._replay:
            self.world.close()

    # -- internals ------------------------------------------------------------------------------------------
    def _train_starts(self):
        ids = self._train_ids
        if ids is None:  # computed on first use: a live env has none
            ids = self._train_ids = self.world.start_ids("train")
            if len(ids) == 0:
                raise ds.DatasetError("the dataset has no valid start pose (visible, not centred, reachable)")
        return ids

    def _sample_live_start(self, split: str, attempts: int = 500):
        want_eval = split == "eval"
        for _ in range(attempts):
            scene = int(self.np_random.integers(self.world.n_scenes))
            flat = int(self.np_random.integers(self.grid.size))
            if bool(is_eval_start(scene * self.grid.size + flat)) != want_eval:
                continue
            _, ratio, parts, _ = self.world.observe(scene, flat)
            if parts and not (ratio is not None and ratio <= self.tau):
                return scene, flat
        raise RuntimeError(f"no start pose with the person visible in {attempts} random poses; check the scene")

    def _observation(self):
        # A copy: Gymnasium requires fresh observation data on every call (users keep what they get).
        if self._replay:
            return self._obs[self.scene][self.flat].copy()
        state = self.world.observe(self.scene, self.flat)[0]
        return (state[None] if self.channel_first else state[:, :, None]).copy()

    def _info(self, out_of_range: bool) -> dict:
        s, f = self.scene, self.flat
        if self._replay:
            parts, box, ratio, success = self._parts[s][f], self._box[s][f], self._ratio[s][f], self._succ[s][f]
        else:
            _, ratio, parts, box = self.world.observe(s, f)
            success = ratio is not None and ratio <= self.tau
        return {"pose": self._poses[f], "scene": s, "parts": parts, "face_box": box, "face": self._normalised(box),
                "ratio": ratio, "success": success, "out_of_range": out_of_range, "start_id": s * self._n + f}

    def _normalised(self, box) -> tuple[float, float, float, float] | None:
        """The face box as fractions of the frame (x, y, w, h), as Transitions carry it for Fig 8."""
        w, h = self.world.frame_size
        if box is None or not w or not h:
            return None
        x, y, bw, bh = box
        return tuple(min(max(float(v), 0.0), 1.0) for v in (x / w, y / h, bw / w, bh / h))


def faces_array(faces) -> np.ndarray:
    """A list of info["face"] values (tuple or None) as Transitions.faces rows: NaN where there is no face."""
    return np.asarray([f if f is not None else (np.nan,) * 4 for f in faces], np.float32).reshape(-1, 4)


def select_scenes(data: ds.CaptureData, persons: list[int] | None = None,
                  variants: list[int] | None = None) -> list[int]:
    """Scene indices of a capture showing one of `persons` in one of `variants` (None: any). Every requested
    person must be there in every requested variant: an evaluation missing a scene would mislabel itself."""
    scenes = [(s["person"], s.get("variant", 0)) for s in data.meta["scenes"]]
    keep = [i for i, (p, v) in enumerate(scenes)
            if (persons is None or p in set(persons)) and (variants is None or v in set(variants))]
    have = {scenes[i] for i in keep}
    want_p = sorted(set(persons)) if persons is not None else sorted({p for p, _ in scenes})
    missing = [f"person {p}" + ("" if variants is None else f" variant {v}")
               for p in want_p for v in (sorted(set(variants)) if variants is not None else [None])
               if not any(q == p and (v is None or w == v) for q, w in have)]
    if missing or not keep:
        raise ds.DatasetError(f"{data.path}: {', '.join(missing) or 'no scene'} not in this capture "
                              f"(its scenes, as (person, variant): {sorted(set(scenes))})")
    return keep


def make_replay_env(dataset: str | Path | list | ds.CaptureData, rig: str | None = None,
                    scenes: list[int] | None = None, persons: list[int] | None = None,
                    variants: list[int] | None = None, augment=None, **kwargs) -> FaceFindEnv:
    """A replay env over a capture. `persons` and `variants` select scenes (train on A, evaluate on B; the
    paper's PTZ protocol trains on one image set of each person and tests on the other). `augment`
    (rl.augment.AugmentConfig) perturbs the 84x84 states it returns; rewards stay the capture's."""
    data = dataset if isinstance(dataset, ds.CaptureData) else ds.load_all(dataset)
    if rig is not None and data.meta["rig"] != rig:
        raise ds.DatasetError(f"{data.path}: a {data.meta['rig']!r} capture cannot feed a {rig!r} env")
    if persons is not None or variants is not None:
        scenes = select_scenes(data, persons, variants)
    tau = kwargs.pop("tau", TAU)
    env = FaceFindEnv(ReplayWorld(data, tau=tau, scenes=scenes), tau=tau, **kwargs)
    if augment is not None and augment.active:
        from facefind_common.envs.augment import AugmentedObservations

        return AugmentedObservations(env, augment)
    return env


def make_sim_env(rig: str = "arm", persons: tuple[int, ...] = (0,), variant: int = 0, *, fine_tilt: bool = False,
                 width: int | None = None, height: int | None = None, detector: DetectorConfig | None = None,
                 randomise=None, seed: int = 0, **kwargs) -> FaceFindEnv:
    """A live-sim env; `randomise` (sim.randomise.Randomisation) draws each episode's light, room, camera
    and pose jitter, and post-processes its frames before the detector sees them."""
    tau = kwargs.pop("tau", TAU)
    world = LiveWorld(rig, tuple(persons), variant, tau, detector, fine_tilt, width, height,
                      randomise=randomise, seed=seed)
    return FaceFindEnv(world, tau=tau, **kwargs)


def register_envs() -> None:
    for rig in ("arm", "ptz"):
        name = rig.capitalize()
        for kind, entry in (("Replay", "make_replay_env"), ("Sim", "make_sim_env")):
            env_id = f"facefind/{name}{kind}-v0"
            if env_id not in gym.registry:
                gym.register(env_id, entry_point=f"facefind_common.envs.env:{entry}", kwargs={"rig": rig})


register_envs()
