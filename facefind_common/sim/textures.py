"""Textures for the lifelike persons and rooms: clothing patterns, crops of real photographs, hair, the
face photo blended into skin, and photo walls and floors.

Every photograph comes from scikit-image's bundled sample data (no download). None shows a human face,
so the Haar detector has nothing to find on a shirt or a wall (PHOTOS lists what each is).
"""

from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

# skimage.data images used as clothing prints, furniture and wall pictures: none shows a person. Left out:
# coins, cell, gravel and immunohistochemistry, where the frontal-face cascade finds "faces" in 3-6 of 10
# views.
PHOTOS: tuple[str, ...] = (
    "coffee", "microaneurysms", "rocket", "hubble_deep_field", "retina", "colorwheel", "stereo_motorcycle", "brick",
    "grass", "moon", "page", "text", "clock",
)
# Photos that read as surfaces (walls, floors) rather than pictures.
SURFACE_PHOTOS: tuple[str, ...] = ("brick", "grass")
FLOOR_PHOTOS: tuple[str, ...] = ("brick", "grass", "moon")
# Room textures are blurred by this (texels; 128 texels per metre): a camera focused on the person sees the
# walls behind slightly out of focus, and sharp fine texture is where the cascade finds false faces.
ROOM_BLUR = 1.2

PATTERNS: tuple[str, ...] = ("plain", "stripes", "checks", "noise", "photo", "denim")


@functools.lru_cache(maxsize=32)
def photo(name: str) -> np.ndarray:
    """An skimage.data image as (H, W, 3) uint8 RGB (grey images repeated, alpha dropped)."""
    from skimage import data  # slow import; only when a texture is built

    if name not in PHOTOS:
        raise ValueError(f"unknown photo {name!r} (expected one of {PHOTOS})")
    img = getattr(data, name)()
    if isinstance(img, tuple):  # stereo_motorcycle: (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8) if img.dtype.kind == "f" else img.astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, :3])
    img.flags.writeable = False
    return img


def photo_crop(name: str, rng: np.random.Generator, size: tuple[int, int], zoom: float = 1.0) -> np.ndarray:
    """A random crop of a photo resized to size (w, h); zoom > 1 crops a smaller region."""
    img = photo(name)
    h, w = img.shape[:2]
    aspect = size[0] / size[1]
    ch = int(min(h, w / aspect) / max(zoom, 1.0))
    cw = int(ch * aspect)
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    return cv2.resize(img[y:y + ch, x:x + cw], size, interpolation=cv2.INTER_AREA)


def pattern(kind: str, colours: list, rng: np.random.Generator, size: tuple[int, int] = (64, 64)) -> np.ndarray:
    """(h, w, 3) uint8 cloth texture. colours: two or more RGB triples in 0..1 (the first is the base)."""
    w, h = size
    base = np.asarray(colours[0], np.float32)
    second = np.asarray(colours[1], np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == "plain":
        img = np.broadcast_to(base, (h, w, 3)).copy()
    elif kind == "stripes":
        period = float(rng.uniform(4, 16))
        duty = float(rng.uniform(0.3, 0.6))
        axis = yy if rng.random() < 0.7 else xx
        band = ((axis / period) % 1.0) < duty
        img = np.where(band[:, :, None], second, base)
    elif kind == "checks":
        period = float(rng.uniform(6, 20))
        a = ((xx / period) % 1.0) < 0.5
        b = ((yy / period) % 1.0) < 0.5
        # A tartan-ish weave: the two colours and their mean where only one band crosses.
        mix = a.astype(np.float32) * 0.5 + b.astype(np.float32) * 0.5
        img = base * (1 - mix[:, :, None]) + second * mix[:, :, None]
    elif kind == "noise":
        cells = int(rng.integers(3, 10))
        field = cv2.resize(rng.random((cells, cells)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        field = np.clip(field, 0, 1)
        img = base * (1 - field[:, :, None]) + second * field[:, :, None]
    elif kind == "photo":
        name = PHOTOS[int(rng.integers(len(PHOTOS)))]
        img = photo_crop(name, rng, (w, h), zoom=float(rng.uniform(1.0, 3.0))).astype(np.float32) / 255
        img = 0.6 * img + 0.4 * img * base  # tinted by the garment's colour
    elif kind == "denim":
        twill = (((xx + yy) / 3.0) % 1.0 < 0.5).astype(np.float32)
        grain = rng.normal(0, 0.04, (h, w)).astype(np.float32)
        img = base * (0.9 + 0.1 * twill + grain)[:, :, None]
    else:
        raise ValueError(f"unknown pattern {kind!r} (expected one of {PATTERNS})")
    # Cloth shading: faint folds so no garment is a flat colour.
    folds = cv2.resize(rng.normal(0, 1, (3, 6)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = img * (1.0 + 0.05 * folds[:, :, None])
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def hair_texture(colour, rng: np.random.Generator, size: tuple[int, int] = (64, 64)) -> np.ndarray:
    """Strands: vertical streaks of lighter and darker shades of the hair colour."""
    w, h = size
    streak = cv2.resize(rng.normal(0, 1, (4, w)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    img = np.asarray(colour, np.float32) * (1.0 + 0.18 * streak[:, :, None])
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def skin_texture(skin, size: tuple[int, int] = (16, 16)) -> np.ndarray:
    return np.clip(np.broadcast_to(np.asarray(skin, np.float32), (size[1], size[0], 3)) * 255, 0, 255).astype(
        np.uint8)


def head_front_texture(face_rgb: np.ndarray, skin, size: tuple[int, int], face_rect: tuple[float, ...],
                       feather: float = 0.12) -> np.ndarray:
    """The front of a head seen head-on: skin, with the face photo in face_rect (x0, y0, x1, y1 as fractions
    of the texture, y down). The photo's shading (its grey level over its mean) modulates the skin colour,
    so any photo takes any skin tone and keeps the grey-level pattern the Haar cascade sees; its outer
    `feather` fraction blends into plain skin, so the photo's background never shows as a square."""
    w, h = size
    tone = np.asarray(skin, np.float32) * 255
    out = np.broadcast_to(tone, (h, w, 3)).copy()
    x0, y0, x1, y1 = (int(round(v * s)) for v, s in zip(face_rect, (w, h, w, h), strict=True))
    fw, fh = x1 - x0, y1 - y0
    face = cv2.resize(face_rgb, (fw, fh), interpolation=cv2.INTER_AREA).astype(np.float32)
    grey = face.mean(axis=2, keepdims=True)
    centre = grey[fh // 4:3 * fh // 4, fw // 4:3 * fw // 4].mean()
    shade = grey / max(float(centre), 1.0)
    face = 0.8 * tone * shade + 0.2 * face
    # Highlights roll off above a knee instead of clipping, so a face on light skin keeps its pattern.
    knee = 200.0
    face = np.where(face > knee, knee + (255 - knee) * (1 - np.exp(-(face - knee) / (255 - knee))), face)
    u = np.minimum(np.arange(fw) + 0.5, fw - np.arange(fw) - 0.5) / (feather * fw)
    v = np.minimum(np.arange(fh) + 0.5, fh - np.arange(fh) - 0.5) / (feather * fh)
    alpha = np.clip(np.minimum(u[None, :], v[:, None]), 0, 1)[:, :, None]
    out[y0:y1, x0:x1] = alpha * face + (1 - alpha) * out[y0:y1, x0:x1]
    return np.clip(out, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------------------
# Rooms


def wall_photo_texture(rng: np.random.Generator, size: tuple[int, int], height_m: float, width_m: float,
                       colour) -> np.ndarray:
    """A wall: a surface photo (brick, plaster-like) or paint, tiled at a real scale, with a few framed
    pictures (photo crops), and a skirting board. size (w, h) px covers width_m x height_m."""
    w, h = size
    px_per_m = w / width_m
    kind = rng.random()
    if kind < 0.3:
        name = SURFACE_PHOTOS[int(rng.integers(len(SURFACE_PHOTOS)))]
        tile_m = float(rng.uniform(1.0, 2.5))
        tile_px = max(8, int(tile_m * px_per_m))
        tile = photo_crop(name, rng, (tile_px, tile_px)).astype(np.float32) / 255
        reps = (h // tile_px + 1, w // tile_px + 1)
        surf = np.tile(tile, (*reps, 1))[:h, :w]
        strength = float(rng.uniform(0.2, 0.6))
        img = (1 - strength) * np.asarray(colour, np.float32) + strength * surf * np.asarray(colour, np.float32) * 1.3
    elif kind < 0.5:  # wallpaper
        second = np.clip(np.asarray(colour, np.float32) * rng.uniform(0.75, 1.2, 3), 0, 1)
        img = pattern("stripes", [colour, second], rng, (w, h)).astype(np.float32) / 255
    else:
        blotch = cv2.resize(rng.normal(0, 1, (6, 16)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        img = (1 + 0.05 * blotch)[:, :, None] * np.asarray(colour, np.float32)
    img = np.ascontiguousarray(img, np.float32)
    for _ in range(int(rng.integers(0, 4))):  # framed pictures between 1.0 and 2.3 m up
        pw_m, ph_m = float(rng.uniform(0.4, 1.4)), float(rng.uniform(0.3, 0.9))
        pw, ph = max(4, int(pw_m * px_per_m)), max(4, int(ph_m * h / height_m))
        cx = int(rng.uniform(0.05, 0.95) * w)
        top_m = float(rng.uniform(1.1 + ph_m, 2.5))
        y0 = int((height_m - min(top_m, height_m - 0.1)) / height_m * h)
        x0 = max(0, min(w - pw, cx - pw // 2))
        y0 = max(0, min(h - ph, y0))
        name = PHOTOS[int(rng.integers(len(PHOTOS)))]
        frame = max(1, pw // 25)
        img[y0:y0 + ph, x0:x0 + pw] = float(rng.uniform(0.05, 0.6))
        img[y0 + frame:y0 + ph - frame, x0 + frame:x0 + pw - frame] = photo_crop(
            name, rng, (pw - 2 * frame, ph - 2 * frame)).astype(np.float32) / 255
    skirting = int(h * (1.0 - 0.10 / height_m))
    img[skirting:] = np.asarray(colour, np.float32) * 0.45
    return cv2.GaussianBlur(img, (0, 0), ROOM_BLUR)


def floor_photo_texture(rng: np.random.Generator, size: tuple[int, int], length_m: float, colour) -> np.ndarray:
    """A floor: wooden boards (procedural), tiles of a surface photo, or a carpet of noise."""
    w, h = size
    px_per_m = w / length_m
    kind = rng.random()
    if kind < 0.4:  # boards along the room
        board = max(2, int(float(rng.uniform(0.1, 0.25)) * px_per_m))
        rows = np.arange(h) // board
        shade = rng.uniform(0.8, 1.15, rows.max() + 1)[rows]
        grain = cv2.resize(rng.normal(0, 1, (h // 4 + 1, 8)).astype(np.float32), (w, h),
                           interpolation=cv2.INTER_LINEAR)
        img = np.asarray(colour, np.float32) * (shade[:, None] + 0.05 * grain)[:, :, None]
        img[(np.arange(h) % board) == 0] *= 0.7
    elif kind < 0.8:
        name = FLOOR_PHOTOS[int(rng.integers(len(FLOOR_PHOTOS)))]
        tile_px = max(8, int(float(rng.uniform(0.5, 1.5)) * px_per_m))
        tile = photo_crop(name, rng, (tile_px, tile_px)).astype(np.float32) / 255
        surf = np.tile(tile, (h // tile_px + 1, w // tile_px + 1, 1))[:h, :w]
        img = surf * np.asarray(colour, np.float32) * 1.4
    else:
        cells = int(rng.integers(20, 60))
        field = cv2.resize(rng.random((cells, cells)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        img = np.asarray(colour, np.float32) * (0.85 + 0.3 * field)[:, :, None]
    return cv2.GaussianBlur(np.ascontiguousarray(img, np.float32), (0, 0), ROOM_BLUR)


def cache_dir() -> Path:
    root = os.environ.get("FACEFIND_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "facefind")
    path = Path(root) / "textures"
    try:
        path.mkdir(parents=True, exist_ok=True)
        if os.access(path, os.W_OK):
            return path
    except OSError:
        pass
    path = Path(tempfile.gettempdir()) / f"facefind-textures-{os.getuid()}"
    path.mkdir(parents=True, exist_ok=True)
    return path
