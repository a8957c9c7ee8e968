"""The simulated persons: who they are (person_spec) and the face photos they wear.

A person is a number 0..N_PERSONS-1. Everything about them (face photo, colours, height, where they stand
relative to each rig) follows from that number, so a capture made today and a live episode next week see
the same person. The geometry built from a spec lives in scene.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

N_BASE_PERSONS = 24  # persons 0..23: the original set (their specs and frames never change)
PARTS: tuple[str, ...] = ("face", "head", "torso", "arms", "legs", "feet")

HEIGHT_RANGE = (1.55, 1.90)  # metres, floor to top of head

# LFW faces (skimage.data.lfw_subset, indices into the first 100 = faces) that the default Haar cascade
# finds when upscaled to every one of 32, 40, 48, 64 and 96 px on a grey canvas (measured: 92 of the 100
# pass; these are the first 23 of them). Person 0 wears the astronaut photo.
LFW_FACES: tuple[int, ...] = (
    0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 14, 15, 16, 17, 18, 19, 20, 21, 23, 24, 25,
)
# More faces: the LFW faces from 26 on that pass the same test (re-measured on a 160x120 grey canvas: 89 of the
# 100 pass there; the original 23 above stay as they are). Persons 24.. wear them, one each: no two persons
# share a face.
EXTRA_LFW_FACES: tuple[int, ...] = (
    26, 27, 28, 29, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 48, 49, 50, 51, 53, 54, 55,
    56, 57, 58, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 84, 85,
    86, 87, 88, 89, 90, 91, 92, 93, 94, 95, 97, 98, 99,
)
N_PERSONS = N_BASE_PERSONS + len(EXTRA_LFW_FACES)  # 91
# Faces kept for testing: no training run may use these persons (train refuses them), so an evaluation on
# them is on faces the policy has never seen, whatever else it was trained on.
TEST_ONLY_PERSONS: tuple[int, ...] = tuple(range(N_PERSONS - 16, N_PERSONS))

# The Haar cascade's box on skimage.data.astronaut() (x, y, w, h): cropping it gives a face framed like an
# LFW crop (the cascade's box is ~0.95 of an upscaled LFW crop).
ASTRONAUT_FACE_BOX = (177, 66, 95, 95)

FACE_SIZE = 0.30  # m, edge of the square face photo on the head

# Palettes to draw clothing and skin from; chosen to differ clearly in grey level as well as hue, since
# the agent sees grayscale.
SKIN_TONES = ((0.96, 0.80, 0.69), (0.88, 0.69, 0.55), (0.76, 0.57, 0.42), (0.55, 0.38, 0.26),
              (0.98, 0.86, 0.76), (0.68, 0.49, 0.36))
HAIR_COLOURS = ((0.10, 0.07, 0.05), (0.35, 0.22, 0.12), (0.75, 0.62, 0.38), (0.45, 0.45, 0.45),
                (0.55, 0.25, 0.10))
SHIRT_COLOURS = ((0.80, 0.15, 0.15), (0.15, 0.35, 0.80), (0.20, 0.60, 0.25), (0.95, 0.85, 0.20),
                 (0.90, 0.90, 0.90), (0.15, 0.15, 0.15), (0.55, 0.25, 0.60), (0.95, 0.55, 0.15))
TROUSER_COLOURS = ((0.10, 0.15, 0.35), (0.20, 0.20, 0.20), (0.45, 0.35, 0.25), (0.60, 0.60, 0.55),
                   (0.25, 0.30, 0.20))
SHOE_COLOURS = ((0.05, 0.05, 0.05), (0.40, 0.25, 0.15), (0.85, 0.85, 0.85), (0.60, 0.10, 0.10))


def face_source(i: int) -> str:
    _check(i)
    if i == 0:
        return "astronaut"
    return f"lfw:{LFW_FACES[i - 1]}" if i < N_BASE_PERSONS else f"lfw:{EXTRA_LFW_FACES[i - N_BASE_PERSONS]}"


def check_training_persons(persons) -> None:
    """ValueError if a training set includes a face reserved for testing (TEST_ONLY_PERSONS)."""
    reserved = sorted(set(int(p) for p in persons) & set(TEST_ONLY_PERSONS))
    if reserved:
        raise ValueError(f"persons {reserved} wear faces reserved for testing ({TEST_ONLY_PERSONS[0]}-"
                         f"{TEST_ONLY_PERSONS[-1]}); train on others and evaluate on these")


def person_spec(i: int) -> dict:
    """Everything that makes person i themselves, JSON-able. Positions are per rig (see rigs.py)."""
    _check(i)
    rng = np.random.default_rng(7919 + 104729 * i)
    # Heights spread evenly over the range (shuffled by person), so every capture set spans it. The base
    # count, not N_PERSONS: adding persons must not move the original 24.
    height = HEIGHT_RANGE[0] + (HEIGHT_RANGE[1] - HEIGHT_RANGE[0]) * ((i * 7) % N_BASE_PERSONS) / (N_BASE_PERSONS - 1)

    def pick(palette):
        return [round(float(c), 3) for c in palette[int(rng.integers(len(palette)))]]

    return {
        "index": i,
        "face": face_source(i),
        "height": round(height, 3),
        "skin": pick(SKIN_TONES),
        "hair": pick(HAIR_COLOURS),
        "shirt": pick(SHIRT_COLOURS),
        "trousers": pick(TROUSER_COLOURS),
        "shoes": pick(SHOE_COLOURS),
        "build": round(float(rng.uniform(0.9, 1.1)), 3),  # shoulder/hip width factor
        # Where they stand, as fractions of each rig's range (rigs.py turns them into metres).
        "lateral_u": round(float(rng.uniform(-1.0, 1.0)), 3),
        "distance_u": round(float(rng.uniform(0.0, 1.0)), 3),
    }


def face_image(source: str, px: int) -> np.ndarray:
    """(px, px, 3) uint8 RGB photo for a face source string."""
    from skimage import data  # slow import; only when a texture is built

    if source == "astronaut":
        x, y, w, h = ASTRONAUT_FACE_BOX
        crop = data.astronaut()[y:y + h, x:x + w]
        return cv2.resize(crop, (px, px), interpolation=cv2.INTER_AREA)
    kind, _, num = source.partition(":")
    if kind != "lfw" or not num.isdigit() or not 0 <= int(num) < 100:
        raise ValueError(f"unknown face source {source!r} (expected 'astronaut' or 'lfw:<0..99>')")
    gray = data.lfw_subset()[int(num)]
    up = cv2.resize((gray * 255).astype(np.float32), (px, px),
                    interpolation=cv2.INTER_CUBIC)
    gray8 = np.clip(up, 0, 255).astype(np.uint8)
    return np.repeat(gray8[:, :, None], 3, axis=2)


def tinted_face(source: str, skin: list[float], px: int) -> np.ndarray:
    """The face photo with a skin tint on grey LFW photos, so face and head read as one surface.

    The tint keeps the grey level's ordering (Haar features only see grey), dimming by at most ~15 %.
    """
    img = face_image(source, px).astype(np.float32)
    if source.startswith("lfw:"):
        tint = np.asarray(skin, np.float32) / max(skin)
        img = img * (0.7 + 0.3 * tint)
    return np.clip(img, 0, 255).astype(np.uint8)


def _check(i: int) -> None:
    if not (isinstance(i, int | np.integer) and 0 <= int(i) < N_PERSONS):
        raise ValueError(f"person must be an int in 0..{N_PERSONS - 1}, got {i!r}")


def head_size(face: float = FACE_SIZE) -> dict[str, float]:
    """Head geometry (m), shared by every person: the face quad is big (cartoon proportions) so a camera
    ~3 m away sees it at >= 35 px, which the Haar cascade needs."""
    return {"face": face, "width": face * 1.18, "height": face * 1.32, "depth": face * 0.9}


@dataclass(frozen=True)
class Placement:
    """Where and how a person stands in the world."""

    x: float  # feet centre (m, world)
    y: float
    yaw: float = 0.0  # rad, 0 = facing the camera (-X)
    head_pitch: float = 0.0  # rad, positive = looking down (towards a low camera)
    arm_pose: int = 0  # 0: arms down, 1: one arm forward, one out
