"""Putting lifelike persons into a Scene: the person themselves (body.py meshes, dressed), other people
as distractors, furniture and an occluder (props.py), and photo cut-out persons.

Distractors stand beside or behind the person and face away from the cameras (110-250 degrees from facing
them) with no face photo, so the detector's "largest face" stays the person's. Props keep out of a
corridor from the cameras to the person, and an occluder covers the legs or one side of the body, never
the face, so every scene keeps the poses where the face is centred.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
import pybullet as p

from facefind_common.sim import body, props, textures
from facefind_common.sim.persons import FACE_SIZE, PARTS, Placement, face_image
from facefind_common.sim.textures import cache_dir

# Cut-out textures are this colour outside the person's mask; Scene.render turns such pixels into room.
KEY = (255, 0, 255)
KEY_GREEN_MAX = 40  # a keyed pixel: green below this, red and blue both above KEY_RB_MIN and 2x green
KEY_RB_MIN = 70


def is_key(rgb: np.ndarray) -> np.ndarray:
    r, g, b = (rgb[:, :, i].astype(np.int16) for i in range(3))
    return (g < KEY_GREEN_MAX) & (r > KEY_RB_MIN) & (b > KEY_RB_MIN) & (r > 2 * g + 30) & (b > 2 * g + 30)


def _base(where) -> tuple[list[float], list[float], np.ndarray]:
    pos = [where.x, where.y, 0.0]
    orn = p.getQuaternionFromEuler([0, 0, math.pi + where.yaw])  # local +x = facing the cameras (-X)
    R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    return pos, list(orn), R


def _material_texture(scene, look: dict, material: str, face_source: str | None, face_px: int,
                      face_rect) -> tuple[int | None, tuple]:
    """(texture id or None, rgba) of a material of a look."""
    if material.startswith("rgb:"):
        return None, (*(float(c) for c in material[4:].split(",")), 1.0)
    if material == "skin":
        return scene.texture("skin", textures.skin_texture(look["skin"])), (1, 1, 1, 1)
    if material == "shoes":
        return scene.texture("shoes", textures.skin_texture(look["shoes"])), (1, 1, 1, 1)
    if material == "hair":
        colour = look["hair"]["colour"]
        return scene.texture("hair", textures.hair_texture(colour, np.random.default_rng(int(sum(colour) * 1e3)))), (
            1, 1, 1, 1)
    if material in ("top", "bottom"):
        g = look[material]
        img = textures.pattern(g["pattern"], g["colours"], np.random.default_rng(g["seed"]))
        return scene.texture(f"cloth-{g['pattern']}", img), (1, 1, 1, 1)
    if material == "face":
        # TinyRenderer samples without filtering: a texture near the head's size on screen aliases least.
        # face_px is the rig's size for the box figure's 0.30 m face; the head is 0.16 m wide.
        w = max(16, int(round(face_px * 2 * body.HEAD_RADII[1] / FACE_SIZE)))
        h = int(round(w * body.HEAD_RADII[2] / body.HEAD_RADII[1]))
        photo = face_image(face_source, 2 * w)
        img = textures.head_front_texture(photo, look["skin"], (w, h), face_rect, feather=0.08)
        return scene.texture(f"head-{face_source.replace(':', '')}-{w}", img), (1, 1, 1, 1)
    raise ValueError(f"unknown material {material!r}")


def add_lifelike(scene, spec: dict, look: dict, where, face_px: int, *, parts: bool = True,
                 face: bool = True) -> np.ndarray:
    """Build a posed, dressed person; returns the world position of their face photo's centre. parts=False
    (distractors) leaves their bodies out of the parts mask; face=False gives them no face photo."""
    look = body.resolve_look(look, spec)
    b = body.build_body(look, spec["height"], where.head_pitch, face=face)
    pos, orn, R = _base(where)
    index = {name: i for i, name in enumerate(PARTS)}
    for piece in b.pieces:
        tex, rgba = _material_texture(scene, look, piece.material, spec.get("face"), face_px, b.face_rect)
        part = index[piece.part] if parts and piece.part is not None else None
        scene.mesh(piece.mesh, pos, orn, texture=tex, rgba=rgba, part=part)
    centre = np.asarray(pos) + R @ b.face_centre
    if parts:
        scene.face_centre = centre
    return centre


def add_surroundings(scene, draw, where) -> None:
    """Furniture, an occluder and other people, as the draw says, around a person standing at `where`."""
    person = (where.x, where.y)
    taken = [person]
    for d in draw.distractors:
        spot = _distractor_spot(d, person, taken)
        if spot is None:
            continue
        taken.append(spot)
        spec = {**_DISTRACTOR_SPEC, "height": d["height"], "face": None}
        add_lifelike(scene, spec, d["look"], Placement(x=spot[0], y=spot[1], yaw=d["yaw"]), 32, parts=False,
                     face=False)
    for prop in draw.props:
        props.add_prop(scene, prop, person, taken)
    if draw.occluder is not None:
        props.add_occluder(scene, draw.occluder, person)


def _distractor_spot(d: dict, person, taken) -> tuple[float, float] | None:
    """Beside or behind the person, inside the room, >= 0.7 m from everyone else; None if no room."""
    x0, y0 = person
    for k in range(8):
        u, v = (d["u"] + 0.37 * k) % 1.0, (d["v"] + 0.61 * k) % 1.0
        x = x0 - 0.3 + u * (5.0 - (x0 - 0.3))
        side = 1 if v < 0.5 else -1
        y = y0 + side * (0.8 + 2.0 * (v * 2 % 1.0))
        if abs(y) > min(3.5, 1.35 * x):
            continue
        if all(math.hypot(x - a, y - b) >= 0.7 for a, b in taken):
            return x, y
    return None


_DISTRACTOR_SPEC = {"skin": [0.8, 0.6, 0.5], "hair": [0.2, 0.1, 0.1], "shirt": [0.5, 0.5, 0.5],
                    "trousers": [0.2, 0.2, 0.2], "shoes": [0.1, 0.1, 0.1], "build": 1.0}


def draw_distractors(n: int, rng: np.random.Generator) -> tuple[dict, ...]:
    out = []
    for _ in range(n):
        look = body.draw_look(rng, skin=True, hair=True, clothing=True, poses=True)
        look["build"] = round(float(rng.uniform(0.9, 1.1)), 3)
        out.append({"look": look, "height": round(float(rng.uniform(1.5, 1.95)), 3),
                    "yaw": round(float(math.radians(rng.uniform(110, 250))), 4),
                    "u": round(float(rng.random()), 4), "v": round(float(rng.random()), 4)})
    return tuple(out)


# ---------------------------------------------------------------------------------------------------------
# Photo cut-out persons

# skimage.data photographs of a person whose face the Haar cascade finds: the GrabCut box and sure
# foreground/background boxes (x, y, w, h, photo pixels) and the face box. The photo is scaled so the face is
# FACE_WIDTH_M wide; a photo cut at the waist stands behind a desk that hides its bottom edge.
CUTOUT_SOURCES = {
    # skimage.data.astronaut (public domain, NASA): upper body to the waist. GrabCut from the box, with the
    # face and chest as sure foreground and the flag and the shuttle model as sure background.
    "astronaut": {"grabcut_box": (30, 5, 345, 507),
                  "sure_fg": ((177, 66, 95, 95), (140, 160, 160, 100), (110, 250, 200, 230)),
                  "sure_bg": ((0, 0, 25, 512), (385, 0, 127, 330)), "face_box": (177, 66, 95, 95)},
}
FACE_WIDTH_M = 0.15


@lru_cache(maxsize=4)
def cutout_rgba(source: str) -> np.ndarray:
    """(H, W, 4) uint8 photo with a GrabCut mask (from the source's box) as alpha, cached on disk."""
    if source not in CUTOUT_SOURCES:
        raise ValueError(f"unknown cut-out source {source!r} (expected one of {sorted(CUTOUT_SOURCES)})")
    from skimage import data

    rgb = np.ascontiguousarray(getattr(data, source)()[:, :, :3])
    path = cache_dir() / f"cutout-mask-{source}.png"
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.exists() else None
    if mask is None or mask.shape != rgb.shape[:2]:
        src = CUTOUT_SOURCES[source]
        mask = grabcut_mask(rgb, src["grabcut_box"], src.get("sure_fg", ()), src.get("sure_bg", ()))
        tmp = path.with_suffix(".tmp.png")
        cv2.imwrite(str(tmp), mask)
        tmp.replace(path)
    out = np.dstack([rgb, mask])
    out.flags.writeable = False
    return out


def grabcut_mask(rgb: np.ndarray, box: tuple[int, int, int, int], sure_fg=(), sure_bg=(),
                 iterations: int = 8) -> np.ndarray:
    """OpenCV GrabCut from a box (outside: background), optionally with boxes of sure foreground and sure
    background (x, y, w, h): 255 = person, 0 = background; the largest component kept, holes filled."""
    mask = np.full(rgb.shape[:2], cv2.GC_BGD, np.uint8)
    x, y, w, h = (int(v) for v in box)
    mask[y:y + h, x:x + w] = cv2.GC_PR_FGD
    for bx, by, bw, bh in sure_bg:
        mask[by:by + bh, bx:bx + bw] = cv2.GC_BGD
    for bx, by, bw, bh in sure_fg:
        mask[by:by + bh, bx:bx + bw] = cv2.GC_FGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg = np.where((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD), 255, 0).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg)
    if n > 1:
        keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        fg = np.where(labels == keep, 255, 0).astype(np.uint8)
    # Fill holes: background not connected to the border is inside the person.
    flood = fg.copy()
    cv2.floodFill(flood, np.zeros((fg.shape[0] + 2, fg.shape[1] + 2), np.uint8), (0, 0), 255)
    return fg | cv2.bitwise_not(flood)


def draw_cutout(rng: np.random.Generator, sources: tuple[str, ...] | None = None) -> dict:
    names = sorted(CUTOUT_SOURCES) if sources is None else list(sources)
    return {"source": names[int(rng.integers(len(names)))], "desk": round(float(rng.uniform(0.72, 0.8)), 3),
            "mirror": bool(rng.random() < 0.5)}


def add_cutout(scene, cut: dict, where) -> None:
    """The photo as a billboard facing the cameras, its face 0.15 m wide at a standing face height, its
    bottom edge behind a desk (the photo ends at the waist). Three quads: face, head and shoulders, body,
    so the parts mask sees them as parts."""
    src = CUTOUT_SOURCES[cut["source"]]
    rgba = cutout_rgba(cut["source"])
    if cut.get("mirror"):
        rgba = rgba[:, ::-1]
    h, w = rgba.shape[:2]
    fx, fy, fw, fh = src["face_box"]
    if cut.get("mirror"):
        fx = w - fx - fw
    m_per_px = FACE_WIDTH_M / fw
    desk = float(cut["desk"])
    # The face centre at a seated-behind-a-desk height; the photo extends down to the desk top.
    face_z = desk + (h - (fy + fh / 2)) * m_per_px
    keyed = np.where(rgba[:, :, 3:] > 127, np.minimum(rgba[:, :, :3], 254), np.array(KEY, np.uint8))
    keyed[:, :, 1] = np.where(rgba[:, :, 3] > 127, np.maximum(keyed[:, :, 1], KEY_GREEN_MAX + 5), 0)
    keyed = np.ascontiguousarray(keyed.astype(np.uint8))
    orn = p.getQuaternionFromEuler([0, 0, math.pi + where.yaw])  # quad normal (local +x) towards -X
    R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    index = {name: i for i, name in enumerate(PARTS)}
    centre_x = w / 2

    def band(y0: int, y1: int, x0: int, x1: int, part: str, offset: float):
        sub = np.ascontiguousarray(keyed[y0:y1, x0:x1])
        t = scene.texture(f"cutout-{cut['source']}-{y0}-{y1}-{x0}-{x1}{'-m' if cut.get('mirror') else ''}", sub)
        # Local quad coordinates: +y = viewer's right = photo columns; z = up.
        cy = ((x0 + x1) / 2 - centre_x) * m_per_px
        cz = desk + (h - (y0 + y1) / 2) * m_per_px
        pos = np.array([where.x, where.y, 0.0]) + R @ np.array([offset, cy, cz])
        body_id = scene.quad(pos.tolist(), list(orn), (x1 - x0) * m_per_px, (y1 - y0) * m_per_px, texture=t,
                             part=index[part])
        scene.keyed_bodies.add(body_id)

    chin = int(fy + fh * 1.05)
    band(0, chin, 0, w, "head", 0.0)
    band(chin, h, 0, w, "torso", 0.0)
    band(fy, fy + fh, fx, fx + fw, "face", 0.002)  # the face over the head band, a hair in front
    scene.face_centre = np.array([where.x, where.y, 0.0]) + R @ np.array(
        [0.002, (fx + fw / 2 - centre_x) * m_per_px, face_z])
    props.add_desk(scene, where, desk, width=w * m_per_px * 1.1)
