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
  x and y) and turn (+- 5 deg per 0.1 m) around where the variant puts them;
- light_colour: each RGB channel of the light scaled by up to 1 +- this;
- auto_exposure: the camera's auto exposure, 0..1 of the way from the frame's exposure to one that puts its
  mean grey at AUTO_EXPOSURE_TARGET (a bright wall behind the person darkens their face, as on a real
  camera); applied before exposure, so the two combine as metering then an exposure error.

Lifelike persons and rooms (body.py, people.py, props.py, textures.py; 0 = off):

- body: a jointed person in real proportions (face 0.15 m square photo on a 0.16 x 0.23 m head, neck,
  shoulders, arms, hands, legs, feet) instead of the box figure with its 0.30 m face;
- skin / hair / clothing / poses (with body): skin tone drawn from light to dark; a hair style (short,
  long, bob, bun, curly, bald) and colour; patterned garments (stripes, checks, noise, denim, crops of
  real photographs), short or long sleeves, trousers, shorts or a skirt; a pose (standing, arms crossed,
  hands in pockets, hands on hips, waving, turned, sitting). Off: palette skin, short hair, plain spec
  colours, standing;
- cutout: the probability that the person is a photo cut-out instead (a real photograph, GrabCut mask,
  standing behind a desk; people.CUTOUT_SOURCES);
- room_photos: walls and floor textured from real photographs (surfaces, framed pictures, boards);
- props: up to this many pieces of furniture and clutter; occlusion: the probability of an occluder
  between camera and person (over the legs or one side, never the face); distractors: up to this many
  other people, facing away.

The preset PEOPLE turns them all on at the strengths a lifelike training capture uses; `--randomise
people` means it, `--randomise people,clothing=0` the same with one part left out (for an ablation).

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
    light_colour: float = 0.0  # +- fraction per RGB channel
    auto_exposure: float = 0.0  # 0..1
    body: float = 0.0  # 0 / 1
    skin: float = 0.0  # 0 / 1 (with body)
    hair: float = 0.0  # 0 / 1 (with body)
    clothing: float = 0.0  # 0 / 1 (with body)
    poses: float = 0.0  # 0 / 1 (with body)
    cutout: float = 0.0  # probability
    room_photos: float = 0.0  # 0 / 1
    props: float = 0.0  # at most this many
    occlusion: float = 0.0  # probability
    distractors: float = 0.0  # at most this many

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
        for name in ("auto_exposure", "cutout", "occlusion", "light_colour"):
            if getattr(self, name) > 1:
                raise ValueError(f"randomisation {name} must be in [0, 1], got {getattr(self, name)!r}")

    @property
    def active(self) -> bool:
        return any(any(getattr(self, f.name)) if f.name == "jpeg_quality" else getattr(self, f.name)
                   for f in fields(self))

    @property
    def changes_scene(self) -> bool:
        """Does a draw rebuild the rig (geometry, light, room), or only post-process frames?"""
        return bool(self.light_deg or self.light_gain or self.wall_colour or self.floor_colour
                    or self.camera_height or self.pose_jitter or self.light_colour or self.body or self.cutout
                    or self.room_photos or self.props or self.occlusion or self.distractors)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, text: str | None) -> Randomisation:
        """'light_deg=20,noise_std=3,jpeg_quality=40-90' -> Randomisation; None or '' -> all off; a leading
        'people' starts from the PEOPLE preset ('people,cutout=0')."""
        if not text:
            return cls()
        base: dict = {}
        head, _, rest = text.partition(",")
        if head.strip() == "people":
            base, text = asdict(PEOPLE), rest
            if not text.strip():
                return PEOPLE
        convert = {f.name: (_int_range if f.name == "jpeg_quality" else float) for f in fields(cls)}
        kw = key_values(text, "--randomise", convert, {"jpeg_quality": "a quality or a range like 40-90"})
        kw = {**base, **kw}
        return cls(**kw)


def _int_range(value: str) -> tuple[int, int]:
    lo, _, hi = value.partition("-")
    return int(lo), int(hi or lo)


# The lifelike preset (`--randomise people`): every part of a lifelike scene on, with the older light and
# camera parts at the strengths randomise_probe checked.
PEOPLE = Randomisation(light_deg=30, light_gain=0.3, exposure=0.5, gamma=0.2, noise_std=3, blur_sigma=1.0,
                       jpeg_quality=(40, 95), camera_height=0.05, pose_jitter=0.1, light_colour=0.15,
                       auto_exposure=0.7, body=1, skin=1, hair=1, clothing=1, poses=1, cutout=0.1,
                       room_photos=1, props=4, occlusion=0.3, distractors=2)

# Bumped whenever a change alters the frames of a lifelike draw (people.py, body.py, props.py, textures.py):
# a capture made with --randomise puts it in its parameters, so an older capture is re-rendered, not re-used.
PEOPLE_VERSION = 4

AUTO_EXPOSURE_TARGET = 0.45  # mean grey (0..1) auto exposure aims for
AUTO_EXPOSURE_GAIN = (0.4, 2.5)  # its range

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
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # multiplies the light's colour
    auto_exposure: float = 0.0
    room_seed: int = -1  # photo walls and floor from this seed; -1 = the plain room
    look: dict | None = None  # body.draw_look: a lifelike person; None = the box figure
    cutout: dict | None = None  # people.draw_cutout: a photo cut-out person instead
    props: tuple = ()  # props.draw_props
    occluder: dict | None = None  # props.draw_occluder
    distractors: tuple = ()  # people.draw_distractors

    def light(self, base: Light) -> Light:
        d = np.asarray(base.direction, float)
        if self.light_angle:
            k = np.asarray(self.light_axis, float)
            c, s = math.cos(self.light_angle), math.sin(self.light_angle)
            d = d * c + np.cross(k, d) * s + k * (k @ d) * (1 - c)  # Rodrigues
        colour = base.colour
        if self.light_tint != (1.0, 1.0, 1.0):
            colour = tuple(float(np.clip(c * t, 0.0, 1.0)) for c, t in zip(base.colour, self.light_tint, strict=True))
        return replace(base, direction=tuple(float(x) for x in d), ambient=base.ambient * self.light_gain,
                       diffuse=base.diffuse * self.light_gain, colour=colour)

    def room(self, base: RoomConfig) -> RoomConfig:
        def shift(colour, by):
            return tuple(float(np.clip(c + b, 0.0, 1.0)) for c, b in zip(colour, by, strict=True))

        return replace(base, wall_colours=tuple(shift(w, self.wall_shift) for w in base.wall_colours),
                       floor_colour=shift(base.floor_colour, self.floor_shift), photo_seed=self.room_seed)

    def to_dict(self) -> dict:
        return asdict(self)


def scene_draw(cfg: Randomisation, rng: np.random.Generator,
               person_rng: np.random.Generator | None = None) -> SceneDraw:
    """One draw. person_rng (default rng) draws the person's look alone, so a capture can dress a person
    the same in both variants while light and room differ. Parts that are off draw nothing from rng, so
    the older parts draw what they always drew."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis) + 1e-12
    lo, hi = cfg.jpeg_quality
    j = cfg.pose_jitter
    draw = SceneDraw(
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
    return replace(draw, **_people_draw(cfg, rng, rng if person_rng is None else person_rng))


def _people_draw(cfg: Randomisation, rng: np.random.Generator, person_rng: np.random.Generator) -> dict:
    from facefind_common.sim import body, people, props

    out: dict = {"auto_exposure": cfg.auto_exposure}
    if cfg.light_colour:
        tint = 1.0 + rng.uniform(-cfg.light_colour, cfg.light_colour, 3)
        out["light_tint"] = tuple(float(t) for t in tint / tint.max())
    if cfg.room_photos:
        out["room_seed"] = int(rng.integers(2**31))
    if cfg.cutout and person_rng.random() < cfg.cutout:
        out["cutout"] = people.draw_cutout(person_rng)
    elif cfg.body:
        out["look"] = body.draw_look(person_rng, skin=bool(cfg.skin), hair=bool(cfg.hair),
                                     clothing=bool(cfg.clothing), poses=bool(cfg.poses))
    if cfg.props:
        out["props"] = props.draw_props(int(rng.integers(0, int(cfg.props) + 1)), rng)
    if cfg.occlusion and rng.random() < cfg.occlusion:
        out["occluder"] = props.draw_occluder(rng)
    if cfg.distractors:
        out["distractors"] = people.draw_distractors(int(rng.integers(0, int(cfg.distractors) + 1)), rng)
    return out


def apply_image(rgb: np.ndarray, draw: SceneDraw, rng: np.random.Generator) -> np.ndarray:
    """The camera's side of a draw on an (H, W, 3) uint8 frame: auto exposure, exposure, gamma, blur, noise,
    JPEG. A draw with everything off returns the frame itself (not a copy), so off means identical frames."""
    if (draw.exposure == 1.0 and draw.gamma == 1.0 and not draw.blur_sigma and not draw.noise_std
            and not draw.jpeg_quality and not draw.auto_exposure):
        return rgb
    exposure = draw.exposure
    if draw.auto_exposure:
        mean = float(np.mean(cv2.mean(rgb)[:3])) / 255.0  # metering over the whole frame
        gain = float(np.clip(AUTO_EXPOSURE_TARGET / max(mean, 1e-3), *AUTO_EXPOSURE_GAIN))
        exposure *= gain ** draw.auto_exposure
    img = rgb
    if exposure != 1.0 or draw.gamma != 1.0:
        # Exposure and gamma map each grey level on its own: one 256-entry table (cv2.LUT), not float maths
        # on every pixel.
        levels = np.clip(np.arange(256, dtype=np.float64) / 255.0 * exposure, 0.0, 1.0) ** draw.gamma
        img = cv2.LUT(img, np.rint(levels * 255.0).astype(np.uint8))
    if draw.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), draw.blur_sigma)
    if draw.noise_std:
        # OpenCV's generator (seeded from rng, so a frame stays a function of the seed) fills whole-grey-level
        # noise ~5x faster than numpy's normal; cv2.add saturates to 0..255.
        cv2.setRNGSeed(int(rng.integers(2**31)))
        noise = np.empty(img.shape, np.int16)
        cv2.randn(noise, (0.0,) * 3, (float(draw.noise_std),) * 3)  # per channel: a scalar sets only the first
        img = cv2.add(img, noise, dtype=cv2.CV_8U)
    out = np.ascontiguousarray(img)
    if draw.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, draw.jpeg_quality])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out
