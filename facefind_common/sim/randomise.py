"""Domain randomisation of the live sim: each episode draws its own light, room, camera and pose jitter.

Every part is one field of `Randomisation` (0 = off; all off = the fixed scenes, frame for frame), so each
can be measured on its own:

- light_deg / light_gain: the light direction turned by up to light_deg about a random axis; ambient and
  diffuse scaled by a factor in [1 - light_gain, 1 + light_gain];
- exposure / gamma: the frame scaled by 2**u, u uniform in [-exposure, exposure] stops, then raised to a
  gamma uniform in [1 - gamma, 1 + gamma];
- wall_colour / floor_colour: each RGB channel of the walls (floor) shifted by up to this much (0..1 units);
- noise_std: Gaussian sensor noise (grey levels, per pixel, fresh each frame); blur_sigma: Gaussian blur of
  sigma uniform in [0, blur_sigma] px; jpeg_quality: (lo, hi) JPEG quality range, 0 = no JPEG;
- camera_height: the camera's height shifted by up to +- this (m); pose_jitter: the person's step (+- m in
  x and y) and turn (+- 5 deg per 0.1 m) around where the variant puts them.

Geometry and light change the rig (scene_draw -> make_rig(..., draw=)); the image parts post-process
the rendered frame (apply_image) before the detector and the 84x84 state see it, so the reward comes from
the detector on the randomised frame, as a real camera's would.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import cv2
import numpy as np

from facefind_common.sim.room import RoomConfig
from facefind_common.sim.scene import Light
from facefind_common.utils.cliargs import arg_type, key_values


@dataclass(frozen=True)
class Randomisation:
    light_deg: float = 0.0
    light_gain: float = 0.0
    exposure: float = 0.0  # stops
    gamma: float = 0.0
    wall_colour: float = 0.0
    floor_colour: float = 0.0
    noise_std: float = 0.0  # grey levels
    blur_sigma: float = 0.0  # px
    jpeg_quality: tuple[int, int] = (0, 0)  # (lo, hi); 0 = off
    camera_height: float = 0.0  # m
    pose_jitter: float = 0.0  # m

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any(not math.isfinite(x) or x < 0 for x in vals):
                raise ValueError(f"randomisation {f.name} must be finite and >= 0, got {v!r}")
        lo, hi = self.jpeg_quality
        if (lo or hi) and not 1 <= lo <= hi <= 100:
            raise ValueError(f"jpeg_quality must be (lo, hi) with 1 <= lo <= hi <= 100, got {self.jpeg_quality}")
        if self.light_gain >= 1 or self.gamma >= 1:
            raise ValueError("light_gain and gamma must be < 1")

    @property
    def active(self) -> bool:
        return any(any(getattr(self, f.name)) if f.name == "jpeg_quality" else getattr(self, f.name)
                   for f in fields(self))

    @property
    def changes_scene(self) -> bool:
        """Does a draw rebuild the rig (geometry, light, room), or only post-process frames?"""
        return bool(self.light_deg or self.light_gain or self.wall_colour or self.floor_colour
                    or self.camera_height or self.pose_jitter)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, text: str | None) -> Randomisation:
        """'light_deg=20,noise_std=3,jpeg_quality=40-90' -> Randomisation; None or '' -> all off."""
        if not text:
            return cls()
        convert = {f.name: (_int_range if f.name == "jpeg_quality" else float) for f in fields(cls)}
        kw = key_values(text, "--randomise", convert, {"jpeg_quality": "a quality or a range like 40-90"})
        return cls(**kw)


def _int_range(value: str) -> tuple[int, int]:
    lo, _, hi = value.partition("-")
    return int(lo), int(hi or lo)


randomise_arg = arg_type(Randomisation.parse)  # argparse type for --randomise: its ValueError is the message


@dataclass(frozen=True)
class SceneDraw:
    """One episode's concrete values (what a rig and apply_image use)."""

    light_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    light_angle: float = 0.0  # rad
    light_gain: float = 1.0
    exposure: float = 1.0  # multiplier
    gamma: float = 1.0
    wall_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    blur_sigma: float = 0.0
    jpeg_quality: int = 0
    camera_dz: float = 0.0
    person_dx: float = 0.0
    person_dy: float = 0.0
    person_dyaw: float = 0.0
    noise_std: float = 0.0

    def light(self, base: Light) -> Light:
        d = np.asarray(base.direction, float)
        if self.light_angle:
            k = np.asarray(self.light_axis, float)
            c, s = math.cos(self.light_angle), math.sin(self.light_angle)
            d = d * c + np.cross(k, d) * s + k * (k @ d) * (1 - c)  # Rodrigues
        return replace(base, direction=tuple(float(x) for x in d), ambient=base.ambient * self.light_gain,
                       diffuse=base.diffuse * self.light_gain)

    def room(self, base: RoomConfig) -> RoomConfig:
        def shift(colour, by):
            return tuple(float(np.clip(c + b, 0.0, 1.0)) for c, b in zip(colour, by, strict=True))

        return replace(base, wall_colours=tuple(shift(w, self.wall_shift) for w in base.wall_colours),
                       floor_colour=shift(base.floor_colour, self.floor_shift))


def scene_draw(cfg: Randomisation, rng: np.random.Generator) -> SceneDraw:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis) + 1e-12
    lo, hi = cfg.jpeg_quality
    j = cfg.pose_jitter
    return SceneDraw(
        light_axis=tuple(float(x) for x in axis), light_angle=math.radians(rng.uniform(-cfg.light_deg, cfg.light_deg)),
        light_gain=float(1 + rng.uniform(-cfg.light_gain, cfg.light_gain)),
        exposure=float(2 ** rng.uniform(-cfg.exposure, cfg.exposure)),
        gamma=float(1 + rng.uniform(-cfg.gamma, cfg.gamma)),
        wall_shift=tuple(float(x) for x in rng.uniform(-cfg.wall_colour, cfg.wall_colour, 3)),
        floor_shift=tuple(float(x) for x in rng.uniform(-cfg.floor_colour, cfg.floor_colour, 3)),
        blur_sigma=float(rng.uniform(0, cfg.blur_sigma)), jpeg_quality=int(rng.integers(lo, hi + 1)) if hi else 0,
        camera_dz=float(rng.uniform(-cfg.camera_height, cfg.camera_height)),
        person_dx=float(rng.uniform(-j, j)), person_dy=float(rng.uniform(-j, j)),
        person_dyaw=float(rng.uniform(-j, j) * math.radians(5) / 0.1), noise_std=cfg.noise_std)


def apply_image(rgb: np.ndarray, draw: SceneDraw, rng: np.random.Generator) -> np.ndarray:
    """The camera's side of a draw on an (H, W, 3) uint8 frame: exposure, gamma, blur, noise, JPEG. A draw
    with everything off returns the frame itself (not a copy), so off means identical frames."""
    if (draw.exposure == 1.0 and draw.gamma == 1.0 and not draw.blur_sigma and not draw.noise_std
            and not draw.jpeg_quality):
        return rgb
    img = rgb.astype(np.float32) / 255.0
    if draw.exposure != 1.0 or draw.gamma != 1.0:
        img = np.clip(img * draw.exposure, 0.0, 1.0) ** draw.gamma
    if draw.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), draw.blur_sigma)
    img = img * 255.0
    if draw.noise_std:
        img = img + rng.normal(0.0, draw.noise_std, img.shape).astype(np.float32)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if draw.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, draw.jpeg_quality])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out
