"""Furniture, clutter and occluders: textured boxes, tubes and ellipsoids around the person.

Sizes are furniture's (cabinets, tables, shelves, plants, lamps, stacked boxes). TinyRenderer's cost grows
with the pixels a body covers, so props stay few and mid-sized; the room's walls stay painted by room.py.
"""

from __future__ import annotations

import math

import numpy as np

from facefind_common.sim import body, textures

KINDS: tuple[str, ...] = ("cabinet", "table", "shelf", "plant", "lamp", "boxes")
CORRIDOR = 0.5  # m kept clear either side of the line from the cameras to the person


def draw_props(n: int, rng: np.random.Generator) -> tuple[dict, ...]:
    return tuple({"kind": KINDS[int(rng.integers(len(KINDS)))], "u": round(float(rng.random()), 4),
                  "v": round(float(rng.random()), 4), "size": round(float(rng.uniform(0.7, 1.3)), 3),
                  "yaw": round(float(rng.uniform(-0.5, 0.5)), 3), "seed": int(rng.integers(2**31))}
                 for _ in range(n))


def draw_occluder(rng: np.random.Generator) -> dict:
    return {"kind": "low" if rng.random() < 0.5 else "side", "side": int(rng.choice([-1, 1])),
            "gap": round(float(rng.uniform(0.5, 1.2)), 3), "edge": round(float(rng.uniform(0.13, 0.25)), 3),
            "size": round(float(rng.uniform(0.8, 1.2)), 3), "seed": int(rng.integers(2**31))}


def _clear(x: float, y: float, r: float, person) -> bool:
    """Is a prop of radius r at (x, y) out of the corridor from the cameras (origin) to the person?"""
    px, py = person
    if x > px + 0.5 + r:
        return True
    t = np.clip((x * px + y * py) / (px * px + py * py), 0.0, 1.0)
    return math.hypot(x - t * px, y - t * py) > CORRIDOR + r


def _surface(scene, rng: np.random.Generator, tag: str) -> tuple[int, tuple]:
    """A texture for a piece of furniture: wood grain, a surface photo or paint."""
    k = rng.random()
    if k < 0.4:
        tone = [float(rng.uniform(0.3, 0.7)), float(rng.uniform(0.2, 0.45)), float(rng.uniform(0.1, 0.3))]
        img = textures.pattern("noise", [tone, [c * 0.7 for c in tone]], rng, (32, 32))
    elif k < 0.75:
        name = textures.PHOTOS[int(rng.integers(len(textures.PHOTOS)))]
        img = textures.photo_crop(name, rng, (64, 64), zoom=float(rng.uniform(1, 2)))
    else:
        colour = [float(c) for c in rng.uniform(0.15, 0.95, 3)]
        img = textures.pattern("plain", [colour, colour], rng, (16, 16))
    return scene.texture(f"prop-{tag}", img), (1, 1, 1, 1)


def _put(scene, mesh, tex_rgba) -> None:
    tex, rgba = tex_rgba
    scene.mesh(mesh, [0, 0, 0], [0, 0, 0, 1], texture=tex, rgba=rgba)


def add_prop(scene, prop: dict, person, taken: list) -> bool:
    """Place one prop somewhere in view, clear of the corridor and of everyone in `taken`; False if no spot."""
    rng = np.random.default_rng(prop["seed"])
    s = prop["size"]
    radius = 0.45 * s
    for k in range(10):
        u, v = (prop["u"] + 0.29 * k) % 1.0, (prop["v"] + 0.53 * k) % 1.0
        x = 1.2 + u * (5.1 - radius - 1.2)
        lim = min(3.9 - radius, 1.4 * x)
        y = -lim + 2 * lim * v
        if _clear(x, y, radius, person) and all(math.hypot(x - a, y - b) > radius + 0.4 for a, b in taken):
            break
    else:
        return False
    taken.append((x, y))
    R = body.rot_z(prop["yaw"])
    c = np.array([x, y, 0.0])
    kind = prop["kind"]
    if kind == "cabinet":
        hx, hy, hz = 0.25 * s, 0.4 * s, float(rng.uniform(0.4, 1.0)) * s
        _put(scene, body.box(c + [0, 0, hz], (hx, hy, hz), R), _surface(scene, rng, kind))
    elif kind == "table":
        top = float(rng.uniform(0.7, 0.78))
        hx, hy = 0.4 * s, 0.6 * s
        surf = _surface(scene, rng, kind)
        _put(scene, body.box(c + [0, 0, top - 0.02], (hx, hy, 0.02), R), surf)
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg = c + R @ np.array([sx * (hx - 0.04), sy * (hy - 0.04), 0])
                _put(scene, body.box(leg + [0, 0, (top - 0.04) / 2], (0.02, 0.02, (top - 0.04) / 2), R), surf)
    elif kind == "shelf":
        hx, hy, hz = 0.18 * s, 0.45 * s, float(rng.uniform(0.8, 1.0))
        img = textures.photo_crop(textures.PHOTOS[int(rng.integers(len(textures.PHOTOS)))], rng, (48, 96))
        tex = scene.texture("prop-shelf", img)
        _put(scene, body.box(c + [0, 0, hz], (hx, hy, hz), R), (tex, (1, 1, 1, 1)))
    elif kind == "plant":
        pot = _surface(scene, rng, "pot")
        _put(scene, body.tube(c, c + [0, 0, 0.35 * s], 0.16 * s, 0.2 * s, seg=8), pot)
        green = [float(rng.uniform(0.1, 0.3)), float(rng.uniform(0.35, 0.6)), float(rng.uniform(0.1, 0.25))]
        leaves = scene.texture("prop-leaves", textures.pattern("noise", [green, [g * 0.5 for g in green]], rng,
                                                               (32, 32)))
        crown = body.ellipsoid((0.3 * s, 0.3 * s, float(rng.uniform(0.35, 0.6)) * s), rings=6, seg=8)
        _put(scene, crown.transformed(np.eye(3), c + [0, 0, 0.35 * s + crown.vertices[:, 2].max()]),
             (leaves, (1, 1, 1, 1)))
    elif kind == "lamp":
        metal = (None, (*[float(rng.uniform(0.1, 0.8))] * 3, 1.0))
        height = float(rng.uniform(1.3, 1.7))
        _put(scene, body.tube(c, c + [0, 0, 0.03], 0.15, 0.15, seg=8), metal)
        _put(scene, body.tube(c, c + [0, 0, height], 0.015, 0.015, seg=6), metal)
        shade = _surface(scene, rng, "shade")
        _put(scene, body.tube(c + [0, 0, height - 0.1], c + [0, 0, height + 0.15], 0.22, 0.13, seg=10), shade)
    elif kind == "boxes":
        z = 0.0
        for _ in range(int(rng.integers(1, 4))):
            hx, hy, hz = (float(v) for v in rng.uniform([0.15, 0.15, 0.1], [0.35, 0.35, 0.25]) * s)
            Ri = body.rot_z(prop["yaw"] + float(rng.uniform(-0.3, 0.3)))
            _put(scene, body.box(c + [0, 0, z + hz], (hx, hy, hz), Ri), _surface(scene, rng, "box"))
            z += 2 * hz
    else:
        raise ValueError(f"unknown prop {kind!r} (expected one of {KINDS})")
    return True


def add_occluder(scene, occ: dict, person) -> None:
    """Between the cameras and the person: a low piece (desk, sofa back) over the legs, or a tall one
    (column, coat stand, plant) whose near edge stops `edge` m (at the person's distance) from the line to
    the face, hiding one side of the body."""
    px, py = person
    rng = np.random.default_rng(occ["seed"])
    x = px - occ["gap"]
    scale = x / px  # lateral distances shrink towards the cameras
    y_line = py * scale
    s = occ["size"]
    surf = _surface(scene, rng, "occluder")
    if occ["kind"] == "low":
        hz = float(rng.uniform(0.3, 0.45)) * s
        _put(scene, body.box([x, y_line + float(rng.uniform(-0.2, 0.2)), hz], (0.2, 0.45 * s, hz)), surf)
    else:
        hy = float(rng.uniform(0.15, 0.3)) * s
        yc = y_line + occ["side"] * (occ["edge"] * scale + hy)
        hz = float(rng.uniform(0.6, 1.0))
        _put(scene, body.box([x, yc, hz], (0.15, hy, hz)), surf)


def add_desk(scene, where, height: float, width: float) -> None:
    """A desk in front of a cut-out person, its top at `height` (the photo's bottom edge hides behind it)."""
    rng = np.random.default_rng(int(height * 1e4))
    tone = [float(rng.uniform(0.3, 0.7)), float(rng.uniform(0.2, 0.45)), float(rng.uniform(0.1, 0.3))]
    surf = (scene.texture("prop-desk", textures.pattern("noise", [tone, [c * 0.7 for c in tone]], rng, (32, 32))),
            (1, 1, 1, 1))
    x = where.x - 0.35
    _put(scene, body.box([x, where.y, height / 2], (0.35, max(0.5, width / 2), height / 2)), surf)
