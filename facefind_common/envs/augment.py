"""Augmentation of the 84x84 state, for replay training: the policy sees perturbed frames while the reward
stays the capture's own detection (which ran on the clean full-resolution frame).

Each part is one flag (off by default), so each can be measured on its own:

- brightness / contrast: s' = (s - 128) * contrast + 128 + brightness, per image;
- noise: additive Gaussian sensor noise of a set standard deviation (grey levels), per pixel;
- blur: a Gaussian blur of a random sigma in [0, blur_sigma], per image;
- shift: DrQ's random shift (Kostrikov et al. 2020): pad by `shift_pad` px replicating the border, crop 84x84
  at a random offset, so content moves by up to the pad in each direction;
- mirror (env only, PTZ): with this probability an episode runs in the mirror image of its scene: every state
  flipped left-right and the pan actions swapped with their opposites (the grid's pan range is symmetric), an
  exact MDP of its own, so one capture teaches both a scene and its mirror.

`augment(states, cfg, rng)` is a pure function on a (B, 84, 84[, 1]) or (B, 1, 84, 84) uint8 batch: the same
rng state gives the same output and the input is never written. `AugmentedObservations` applies it to an
env's observations with per-episode parameters (one camera's brightness, blur and offset for a whole
episode; fresh noise every frame), which is the domain randomisation the replay env can afford.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import cv2
import gymnasium as gym
import numpy as np

from facefind_common.utils.cliargs import arg_type, key_values


@dataclass(frozen=True)
class AugmentConfig:
    brightness: float = 0.0  # +- grey levels, uniform per image
    contrast: float = 0.0  # +- fraction, uniform per image: contrast factor in [1 - c, 1 + c]
    noise_std: float = 0.0  # grey levels, Gaussian per pixel
    blur_sigma: float = 0.0  # px: sigma uniform in [0, blur_sigma] per image
    shift_pad: int = 0  # px: DrQ random shift by up to this many pixels
    mirror: float = 0.0  # probability per episode of the mirror-image scene (AugmentedObservations, PTZ)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"augment {f.name} must be a finite number >= 0, got {v!r}")
        if self.contrast >= 1:
            raise ValueError(f"augment contrast must be < 1 (the factor stays positive), got {self.contrast}")
        if self.mirror > 1:
            raise ValueError(f"augment mirror is a probability in [0, 1], got {self.mirror}")

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))

    @property
    def image_active(self) -> bool:  # the parts augment() applies to a batch of states
        return any(getattr(self, f.name) for f in fields(self) if f.name != "mirror")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, text: str | None) -> AugmentConfig:
        """'brightness=20,noise_std=4,shift_pad=4' -> AugmentConfig; None or '' -> all off."""
        if not text:
            return cls()
        convert = {f.name: (int if f.name == "shift_pad" else float) for f in fields(cls)}
        kw = key_values(text, "--augment", convert, {"shift_pad": "a whole number of pixels"})
        return cls(**kw)


augment_arg = arg_type(AugmentConfig.parse)  # argparse type for --augment: its ValueError is the message


@dataclass(frozen=True)
class Draw:
    """The per-image random parameters of one augmentation (so an episode can keep them)."""

    brightness: np.ndarray  # (B,)
    contrast: np.ndarray  # (B,)
    sigma: np.ndarray  # (B,)
    dx: np.ndarray  # (B,) int
    dy: np.ndarray  # (B,) int


def draw(n: int, cfg: AugmentConfig, rng: np.random.Generator) -> Draw:
    p = cfg.shift_pad
    return Draw(brightness=rng.uniform(-cfg.brightness, cfg.brightness, n),
                contrast=1.0 + rng.uniform(-cfg.contrast, cfg.contrast, n),
                sigma=rng.uniform(0.0, cfg.blur_sigma, n),
                dx=rng.integers(-p, p + 1, n), dy=rng.integers(-p, p + 1, n))


def augment(states: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator, params: Draw | None = None) -> np.ndarray:
    """A perturbed copy of a uint8 batch of states (any layout with 84x84 as the last two non-unit axes)."""
    states = np.asarray(states)
    if states.dtype != np.uint8:
        raise ValueError(f"augment expects uint8 states, got {states.dtype}")
    if not cfg.image_active:
        return states.copy()
    n = states.shape[0]
    img = states.reshape(n, *_hw(states.shape)).astype(np.float32)
    d = params if params is not None else draw(n, cfg, rng)
    if cfg.shift_pad:
        img = _shift(img, d.dx, d.dy, cfg.shift_pad)
    if cfg.blur_sigma:
        img = np.stack([cv2.GaussianBlur(x, (0, 0), float(s)) if s > 0.05 else x for x, s in zip(img, d.sigma,
                                                                                                    strict=True)])
    if cfg.brightness or cfg.contrast:
        img = (img - 128.0) * d.contrast[:, None, None] + 128.0 + d.brightness[:, None, None]
    if cfg.noise_std:
        img = img + rng.normal(0.0, cfg.noise_std, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(states.shape)


def _hw(shape: tuple[int, ...]) -> tuple[int, int]:
    spatial = [s for s in shape[1:] if s != 1]
    if len(spatial) != 2:
        raise ValueError(f"augment expects (B, H, W) with optional unit channel axes, got {shape}")
    return spatial[0], spatial[1]


def _shift(img: np.ndarray, dx: np.ndarray, dy: np.ndarray, pad: int) -> np.ndarray:
    """DrQ: replicate-pad by `pad`, crop back at offset (pad + dy, pad + dx): content moves by (-dx, -dy)."""
    h, w = img.shape[1:]
    padded = np.pad(img, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    out = np.empty_like(img)
    for i in range(len(img)):
        y, x = pad + int(dy[i]), pad + int(dx[i])
        out[i] = padded[i, y:y + h, x:x + w]
    return out


def mirror_actions(grid) -> list[int]:
    """For each action, the action that does in the mirror-image scene what it does in the real one: pan
    moves swap with their opposites, tilt moves stay. ValueError unless the grid is a PTZ grid whose pan
    range is symmetric about 0 (then the mirror scene has the same limits)."""
    from facefind_common.core.mdp import ACTIONS

    spec = grid.to_dict()
    pan = [a for a in spec["axes"] if a["name"] == "pan"]
    if spec.get("rig") != "ptz" or not pan:
        raise ValueError(f"augment mirror needs a ptz capture (pan and tilt), not {spec.get('rig')!r}")
    first, last = pan[0]["start"], pan[0]["start"] + (pan[0]["count"] - 1) * pan[0]["step"]
    if not np.isclose(first, -last, atol=1e-6):
        raise ValueError(f"augment mirror needs a pan range symmetric about 0, this grid's is {first:.4f}..{last:.4f}")
    table = ACTIONS["ptz"]
    out = []
    for a in table:
        twin = a if a.axis != "pan" else next(b for b in table if b.axis == "pan" and np.isclose(b.delta, -a.delta))
        out.append(table.index(twin))
    return out


class AugmentedObservations(gym.Wrapper):
    """An env whose observations are augmented: parameters drawn at reset and kept for the episode (one
    camera, one light, the scene or its mirror image), sensor noise fresh every frame. Rewards, terminations
    and info are untouched (info["mirrored"] says which scene an episode ran in)."""

    def __init__(self, env: gym.Env, cfg: AugmentConfig, seed: int = 0):
        super().__init__(env)
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.params = draw(1, cfg, self.rng)
        self.swap = mirror_actions(env.unwrapped.grid) if cfg.mirror else None
        self.mirrored = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self.params = draw(1, self.cfg, self.rng)
        self.mirrored = bool(self.cfg.mirror) and bool(self.rng.random() < self.cfg.mirror)
        return self._augment(obs), {**info, "mirrored": self.mirrored}

    def step(self, action):
        if self.mirrored:
            action = self.swap[int(action)]
        obs, r, term, trunc, info = self.env.step(action)
        return self._augment(obs), r, term, trunc, {**info, "mirrored": self.mirrored}

    def _augment(self, obs: np.ndarray) -> np.ndarray:
        if self.mirrored:
            obs = np.flip(obs, axis=-1 if obs.shape[-1] != 1 else -2)  # the width axis, (84, 84, 1) or (1, 84, 84)
        return augment(obs[None], self.cfg, self.rng, self.params)[0]
