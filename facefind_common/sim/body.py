"""Lifelike persons: a jointed body of low-poly meshes in real proportions, dressed and posed.

A look (`draw_look`, JSON-able) says how a person appears in one scene: skin tone, hair style and colour,
top and bottom garments (pattern, colours, sleeves), shoes, pose. `build_body` turns a look into meshes
in the person's own frame (x forward, y left, z up, feet at the origin), grouped by body part and material.

Proportions follow standing adult anthropometry as fractions of stature H (chin 0.87 H, shoulders
0.82 H, hips 0.51 H, knees 0.285 H); the head is 0.16 m wide and 0.23 m chin to crown, the face photo
0.15 m square from the chin up, so the face is as large against the body as a real one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import textures

POSES: tuple[str, ...] = ("standing", "arms_crossed", "pockets", "hands_on_hips", "wave", "turned", "sitting")
HAIR_STYLES: tuple[str, ...] = ("short", "long", "bob", "bun", "curly", "bald")
BOTTOMS: tuple[str, ...] = ("trousers", "trousers", "shorts", "skirt")

HEAD_RADII = (0.100, 0.080, 0.115)  # m: half depth, half width, half height (chin to crown 0.23)
FACE_PHOTO = 0.15  # m, edge of the square face photo, its bottom edge at the chin
# Skin: albedo from light to dark (sRGB, 0..1), drawn continuously between these (a colour checker's "light
# skin" patch is (0.76, 0.59, 0.51), "dark skin" (0.45, 0.32, 0.27)). Lighter skin would clip the face photo.
SKIN_LIGHT = (0.86, 0.68, 0.56)
SKIN_DARK = (0.30, 0.20, 0.14)
HAIR_COLOURS = ((0.08, 0.06, 0.05), (0.25, 0.16, 0.09), (0.45, 0.30, 0.16), (0.78, 0.64, 0.40),
                (0.55, 0.25, 0.10), (0.60, 0.60, 0.60), (0.88, 0.86, 0.82))
GARMENT_COLOURS = ((0.80, 0.15, 0.15), (0.15, 0.35, 0.80), (0.20, 0.55, 0.25), (0.95, 0.85, 0.20),
                   (0.92, 0.92, 0.90), (0.12, 0.12, 0.13), (0.55, 0.25, 0.60), (0.95, 0.55, 0.15),
                   (0.10, 0.15, 0.35), (0.45, 0.35, 0.25), (0.60, 0.60, 0.55), (0.70, 0.55, 0.45),
                   (0.30, 0.45, 0.55), (0.85, 0.70, 0.75))


def draw_look(rng: np.random.Generator, *, skin: bool, hair: bool, clothing: bool, poses: bool) -> dict:
    """One scene's look of a person. An aspect whose flag is off is None: resolve_look fills it from the
    person's spec (palette skin, short hair in the spec's colour, plain spec colours); poses off = standing."""

    def colour(palette):
        return [round(float(c), 3) for c in palette[int(rng.integers(len(palette)))]]

    look: dict = {"skin": None, "hair": None, "top": None, "bottom": None, "shoes": None}
    if skin:
        t = float(rng.random())
        tone = [a + (b - a) * t for a, b in zip(SKIN_LIGHT, SKIN_DARK, strict=True)]
        look["skin"] = [round(float(np.clip(c * rng.uniform(0.95, 1.05), 0, 1)), 3) for c in tone]
    if hair:
        look["hair"] = {"style": HAIR_STYLES[int(rng.integers(len(HAIR_STYLES)))], "colour": colour(HAIR_COLOURS)}
    if clothing:
        look["top"] = {"pattern": textures.PATTERNS[int(rng.integers(len(textures.PATTERNS)))],
                       "colours": [colour(GARMENT_COLOURS), colour(GARMENT_COLOURS)],
                       "sleeves": "short" if rng.random() < 0.35 else "long", "seed": int(rng.integers(2**31))}
        kind = BOTTOMS[int(rng.integers(len(BOTTOMS)))]
        pattern = "denim" if rng.random() < 0.4 else textures.PATTERNS[int(rng.integers(len(textures.PATTERNS)))]
        colours = [colour(GARMENT_COLOURS), colour(GARMENT_COLOURS)]
        look["bottom"] = {"kind": kind, "pattern": pattern, "colours": colours, "seed": int(rng.integers(2**31))}
        look["shoes"] = colour(GARMENT_COLOURS)
    look["pose"] = POSES[int(rng.integers(len(POSES)))] if poses else "standing"
    look["turn"] = round(float(rng.choice([-1, 1]) * rng.uniform(0.35, 0.75)), 4) if look["pose"] == "turned" else 0.0
    return look


def resolve_look(look: dict, spec: dict) -> dict:
    """The look with every aspect drawn as None taken from the person's spec (persons.person_spec)."""
    out = dict(look)
    if out["skin"] is None:
        out["skin"] = list(spec["skin"])
    if out["hair"] is None:
        out["hair"] = {"style": "short", "colour": list(spec["hair"])}
    if out["top"] is None:
        out["top"] = {"pattern": "plain", "colours": [list(spec["shirt"])] * 2, "sleeves": "long", "seed": 0}
    if out["bottom"] is None:
        out["bottom"] = {"kind": "trousers", "pattern": "plain", "colours": [list(spec["trousers"])] * 2, "seed": 0}
    if out["shoes"] is None:
        out["shoes"] = list(spec["shoes"])
    out.setdefault("build", spec.get("build", 1.0))
    return out


# ---------------------------------------------------------------------------------------------------------
# Meshes


@dataclass
class Mesh:
    vertices: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3)
    uvs: np.ndarray  # (N, 2)
    indices: np.ndarray  # (M,) int, triangles

    def transformed(self, R: np.ndarray, t) -> Mesh:
        return Mesh(self.vertices @ R.T + np.asarray(t, float), self.normals @ R.T, self.uvs, self.indices)


def merge(meshes: list[Mesh]) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(np.concatenate([m.vertices for m in meshes]), np.concatenate([m.normals for m in meshes]),
                np.concatenate([m.uvs for m in meshes]),
                np.concatenate([m.indices + o for m, o in zip(meshes, offsets, strict=True)]))


def _basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def tube(a, b, ra: float, rb: float, seg: int = 8, caps: bool = True) -> Mesh:
    """A frustum from a to b (radii ra, rb); texture u around, v along."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = np.linalg.norm(d)
    d = d / length
    u, v = _basis(d)
    ang = np.linspace(0, 2 * math.pi, seg + 1)
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v  # (seg+1, 3)
    slope = (ra - rb) / length
    normal = ring + slope * d
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    verts = [a + ra * ring, b + rb * ring]
    norms = [normal, normal]
    uvs = [np.stack([ang / (2 * math.pi), np.zeros(seg + 1)], 1), np.stack([ang / (2 * math.pi), np.ones(seg + 1)], 1)]
    idx = []
    n = seg + 1
    for i in range(seg):
        idx += [i, i + 1, n + i + 1, i, n + i + 1, n + i]
    if caps:
        base = 2 * n
        verts += [a[None], b[None]]
        norms += [-d[None], d[None]]
        uvs += [np.array([[0.5, 0.0]]), np.array([[0.5, 1.0]])]
        for i in range(seg):
            idx += [base, i + 1, i, base + 1, n + i, n + i + 1]
    return Mesh(np.concatenate(verts), np.concatenate(norms), np.concatenate(uvs), np.asarray(idx, np.int64))


def ellipsoid(radii, rings: int = 8, seg: int = 12, lon: tuple[float, float] = (0.0, 2 * math.pi),
              keep=None, uv_planar: tuple[float, float, float] | None = None) -> Mesh:
    """An ellipsoid at the origin over longitudes lon (0 = +x, towards +y). keep(unit_dirs) -> bool per
    vertex drops triangles with a dropped vertex (hair caps). uv_planar=(half_width, z_bottom, z_top):
    texture projected along x (the face), else u = longitude, v = latitude."""
    rx, ry, rz = radii
    lat = np.linspace(math.pi / 2, -math.pi / 2, rings + 1)
    lo = np.linspace(lon[0], lon[1], seg + 1)
    la, lg = np.meshgrid(lat, lo, indexing="ij")
    unit = np.stack([np.cos(la) * np.cos(lg), np.cos(la) * np.sin(lg), np.sin(la)], -1).reshape(-1, 3)
    verts = unit * np.array([rx, ry, rz])
    normals = unit / np.array([rx, ry, rz])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    if uv_planar is not None:
        hw, z0, z1 = uv_planar
        uvs = np.stack([0.5 + verts[:, 1] / (2 * hw), (verts[:, 2] - z0) / (z1 - z0)], 1)
    else:
        uvs = np.stack([((lg - lon[0]) / (lon[1] - lon[0])).ravel(), ((la + math.pi / 2) / math.pi).ravel()], 1)
    ok = np.ones(len(verts), bool) if keep is None else keep(unit)
    idx = []
    n = seg + 1
    for r in range(rings):
        for s in range(seg):
            a, b, c, d = r * n + s, r * n + s + 1, (r + 1) * n + s + 1, (r + 1) * n + s
            # Outward winding: (a, d, c) and (a, c, b) for latitude going down and longitude going left.
            for tri in ((a, d, c), (a, c, b)):
                if ok[list(tri)].all():
                    idx += tri
    return Mesh(verts, normals, uvs, np.asarray(idx, np.int64))


def box(centre, half, R: np.ndarray | None = None) -> Mesh:
    """An axis-aligned box (then rotated by R about its centre), each face textured 0..1."""
    hx, hy, hz = half
    faces = []
    for axis in range(3):
        for sign in (-1, 1):
            n = np.zeros(3)
            n[axis] = sign
            a1, a2 = [(axis + 1) % 3, (axis + 2) % 3]
            corners = []
            for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis] = sign
                p[a1], p[a2] = s1, s2
                corners.append(p * np.array([hx, hy, hz]))
            corners = np.array(corners)
            if sign < 0:
                corners = corners[::-1]
            faces.append(Mesh(corners, np.repeat(n[None], 4, 0), np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float),
                              np.array([0, 1, 2, 0, 2, 3])))
    m = merge(faces)
    return m.transformed(np.eye(3) if R is None else R, centre)


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


# ---------------------------------------------------------------------------------------------------------
# The body


@dataclass
class Piece:
    """One pybullet body to create: a mesh in the person's frame, its material and its part."""

    part: str | None  # persons.PARTS name, or None (chair: not the person)
    mesh: Mesh
    material: str  # "skin", "hair", "top", "bottom", "shoes", "face", or "rgb:r,g,b"


@dataclass
class Body:
    pieces: list[Piece] = field(default_factory=list)
    face_centre: np.ndarray = field(default_factory=lambda: np.zeros(3))  # person frame
    face_normal: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0]))
    face_rect: tuple[float, float, float, float] = (0, 0, 1, 1)  # photo in the head-front texture
    height: float = 0.0  # top of the head above the floor, as posed

    def add(self, part, mesh, material):
        self.pieces.append(Piece(part, mesh, material))


# Arm directions per pose, for the left arm (side +1; the right arm mirrors y): upper arm, forearm.
_ARMS = {
    "standing": (((0.0, 0.12, -1.0), (0.08, 0.05, -1.0)),) * 2,
    "arms_crossed": (((0.30, 0.10, -1.0), (0.55, -1.0, 0.35)), ((0.30, 0.10, -1.0), (0.65, -1.0, 0.50))),
    "pockets": (((-0.10, 0.30, -1.0), (0.45, -0.25, -1.0)),) * 2,
    "hands_on_hips": (((-0.25, 0.95, -1.0), (0.35, -0.9, -0.35)),) * 2,
    "wave": (((0.0, 0.12, -1.0), (0.08, 0.05, -1.0)), ((0.15, 1.0, 0.25), (0.1, 0.15, 1.0))),
    "turned": (((0.05, 0.12, -1.0), (0.15, 0.05, -1.0)),) * 2,
    "sitting": (((0.35, 0.12, -1.0), (1.0, 0.0, -0.15)),) * 2,
}


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def build_body(look: dict, height: float, head_pitch: float = 0.0, face: bool = True) -> Body:
    """Meshes of a posed person of stature `height` (m) in their own frame. face=False leaves the head's
    front as plain skin (distractors: no second face for the detector)."""
    H = height
    b = float(look.get("build", 1.0))
    pose = look["pose"]
    out = Body()
    sitting = pose == "sitting"
    hip_z = 0.51 * H
    seat = 0.46
    dz = (seat + 0.07 - hip_z) if sitting else 0.0  # the upper body drops onto the seat
    turn = float(look.get("turn", 0.0))

    # Legs and feet.
    leg_y = 0.09 * b
    bottom = look["bottom"]
    for side in (-1, 1):
        y = side * leg_y
        hip = np.array([0.0, y, hip_z + dz])
        if sitting:
            knee = np.array([0.225 * H, side * (leg_y + 0.02), hip[2]])
            ankle = np.array([knee[0] + 0.06, side * (leg_y + 0.03), 0.045 * H])
        else:
            knee = np.array([0.01, side * (leg_y + 0.005), 0.285 * H])
            ankle = np.array([0.0, side * (leg_y + 0.01), 0.045 * H])
        thigh_r, knee_r, calf_r, ankle_r = 0.078 * b, 0.055 * b, 0.055 * b, 0.036 * b
        if bottom["kind"] == "trousers":
            out.add("legs", tube(hip, knee, thigh_r, knee_r), "bottom")
            out.add("legs", tube(knee, ankle, calf_r, ankle_r + 0.006), "bottom")
        else:
            cut = 0.45 if bottom["kind"] == "shorts" else 0.0
            mid = hip + (knee - hip) * cut
            if cut:
                out.add("legs", tube(hip, mid, thigh_r + 0.008, thigh_r * 0.9 + 0.008), "bottom")
            out.add("legs", tube(mid, knee, thigh_r * 0.85, knee_r * 0.85), "skin")
            out.add("legs", tube(knee, ankle, calf_r * 0.85, ankle_r * 0.85), "skin")
        foot_yaw = side * 0.12
        R = rot_z(foot_yaw)
        out.add("feet", box(ankle + R @ np.array([0.06, 0.0, 0.0]) - np.array([0, 0, ankle[2] - 0.035]),
                            (0.13, 0.045, 0.035), R), "shoes")
    if bottom["kind"] == "skirt":
        top_z = 0.53 * H + dz
        if sitting:
            out.add("legs", tube([0.0, 0, top_z], [0.2 * H, 0, top_z - 0.08], 0.17 * b, 0.20 * b), "bottom")
        else:
            out.add("legs", tube([0.0, 0, top_z], [0.02, 0, 0.33 * H], 0.16 * b, 0.24 * b), "bottom")

    # Torso: a loft of elliptical rings (z, half width, half depth), shirt on top, trousers at the hips.
    rings = [(0.835, 0.11, 0.070), (0.815, 0.19, 0.100), (0.76, 0.19, 0.110), (0.68, 0.165, 0.105),
             (0.60, 0.155, 0.100), (0.53, 0.175, 0.105), (0.49, 0.17, 0.10)]
    torso_parts = [(rings[:6], "top"), (rings[4:], "bottom" if bottom["kind"] != "skirt" else "bottom")]
    for rs, material in torso_parts:
        out.add("torso", _loft([(z * H + dz, hy * b * H / 1.75, hx * b * H / 1.75) for z, hy, hx in rs]), material)

    # Arms.
    shoulder_z = 0.805 * H + dz
    up_len, fore_len = 0.186 * H, 0.146 * H
    sleeves = look["top"]["sleeves"]
    for k, side in enumerate((-1, 1)):
        upper, fore = _ARMS[pose][k]
        m = np.array([1.0, side, 1.0])
        d1, d2 = _unit(np.array(upper) * m), _unit(np.array(fore) * m)
        shoulder = np.array([0.0, side * 0.175 * b * H / 1.75, shoulder_z])
        elbow = shoulder + d1 * up_len
        wrist = elbow + d2 * fore_len
        if pose == "arms_crossed" and k == 1:
            elbow, wrist = elbow + [0.015, 0, 0.02], wrist + [0.015, 0, 0.02]
        out.add("arms", tube(shoulder, elbow, 0.05 * b, 0.04 * b), "top")
        out.add("arms", tube(elbow, wrist, 0.04 * b, 0.031 * b), "top" if sleeves == "long" else "skin")
        if pose != "pockets":
            hand = ellipsoid((0.03, 0.025, 0.045), rings=4, seg=6)
            R = _frame_along(d2)
            out.add("arms", hand.transformed(R, wrist + d2 * 0.05), "skin")

    # Neck and head (the head turns back towards the camera when the body is turned, and pitches).
    chin_z = 0.87 * H + dz
    rx, ry, rz = HEAD_RADII
    head_c = np.array([0.0, 0.0, chin_z + rz])
    out.add("head", tube([-0.015, 0, shoulder_z - 0.03], [-0.01, 0, chin_z + 0.04], 0.052, 0.048), "skin")
    Rh = rot_z(-0.85 * turn) @ rot_y(head_pitch)
    pivot = np.array([-0.01, 0.0, chin_z])  # the head turns about the top of the neck

    def head_mesh(mesh: Mesh) -> Mesh:
        return mesh.transformed(Rh, Rh @ (head_c - pivot) + pivot)

    photo_bottom, photo_top = -rz + 0.005, -rz + 0.005 + FACE_PHOTO
    front = ellipsoid(HEAD_RADII, rings=10, seg=8, lon=(-math.pi / 2, math.pi / 2), uv_planar=(ry, -rz, rz))
    out.add("face", head_mesh(front), "face" if face else "skin")
    out.add("head", head_mesh(ellipsoid(HEAD_RADII, rings=8, seg=8, lon=(math.pi / 2, 3 * math.pi / 2))), "skin")
    for mesh in _hair(look["hair"]["style"]):
        out.add("head", head_mesh(mesh), "hair")
    out.face_rect = ((ry - FACE_PHOTO / 2) / (2 * ry), (rz - photo_top) / (2 * rz),
                     (ry + FACE_PHOTO / 2) / (2 * ry), (rz - photo_bottom) / (2 * rz))
    zc = (photo_top + photo_bottom) / 2
    local = np.array([rx * math.sqrt(max(0.0, 1 - (zc / rz) ** 2)), 0.0, zc])
    out.face_centre = Rh @ (head_c + local - pivot) + pivot
    out.face_normal = Rh @ np.array([1.0, 0, 0])
    out.height = chin_z + 2 * rz

    if sitting:  # a chair under them (not part of the person)
        wood = "rgb:0.35,0.22,0.12"
        out.add(None, box([0.12, 0, seat - 0.02], (0.22, 0.22, 0.025)), wood)
        out.add(None, box([-0.12, 0, seat + 0.30], (0.02, 0.21, 0.30)), wood)
        for sx in (-0.08, 0.32):
            for sy in (-0.19, 0.19):
                out.add(None, box([sx, sy, (seat - 0.045) / 2], (0.018, 0.018, (seat - 0.045) / 2)), wood)
    if turn:
        Rt = rot_z(turn)
        for piece in out.pieces:
            # The head was already turned back relative to the body; turning everything keeps that.
            piece.mesh = piece.mesh.transformed(Rt, np.zeros(3))
        out.face_centre = Rt @ out.face_centre
        out.face_normal = Rt @ out.face_normal
    return out


def _frame_along(d: np.ndarray) -> np.ndarray:
    """Rotation taking local z onto d (hands hang along the forearm)."""
    u, v = _basis(d)
    return np.column_stack([u, v, d])


def _loft(rings: list[tuple[float, float, float]], seg: int = 12) -> Mesh:
    """Elliptical rings (z, half width y, half depth x) joined top to bottom, capped."""
    ang = np.linspace(0, 2 * math.pi, seg + 1)
    verts, norms, uvs = [], [], []
    zs = [r[0] for r in rings]
    for z, hy, hx in rings:
        verts.append(np.stack([hx * np.cos(ang), hy * np.sin(ang), np.full_like(ang, z)], 1))
        n = np.stack([np.cos(ang) / hx, np.sin(ang) / hy, np.zeros_like(ang)], 1)
        norms.append(n / np.linalg.norm(n, axis=1, keepdims=True))
        uvs.append(np.stack([ang / (2 * math.pi), np.full_like(ang, (z - zs[-1]) / (zs[0] - zs[-1] + 1e-9))], 1))
    n = seg + 1
    idx = []
    for r in range(len(rings) - 1):
        for s in range(seg):
            a, b2, c, d = r * n + s, r * n + s + 1, (r + 1) * n + s + 1, (r + 1) * n + s
            idx += [a, d, c, a, c, b2]
    base = len(rings) * n
    verts += [np.array([[0, 0, zs[0]]]), np.array([[0, 0, zs[-1]]])]
    norms += [np.array([[0, 0, 1.0]]), np.array([[0, 0, -1.0]])]
    uvs += [np.array([[0.5, 1.0]]), np.array([[0.5, 0.0]])]
    last = (len(rings) - 1) * n
    for s in range(seg):
        idx += [base, s, s + 1, base + 1, last + s + 1, last + s]
    return Mesh(np.concatenate(verts), np.concatenate(norms), np.concatenate(uvs), np.asarray(idx, np.int64))


def _hair(style: str) -> list[Mesh]:
    """Hair as caps over the head (vertices kept above a hairline that runs lower at the back and sides)."""
    if style == "bald":
        return []
    rx, ry, rz = HEAD_RADII

    def cap(front: float, side: float, back: float, grow: float):
        def keep(u):
            nx, nz = u[:, 0], u[:, 2]
            t = np.where(nx >= 0, side + (front - side) * nx, side + (back - side) * (-nx))
            return nz >= t

        return ellipsoid((rx + grow, ry + grow, rz + grow * 0.8), rings=12, seg=16, keep=keep)

    if style == "short":
        return [cap(0.38, -0.2, -0.55, 0.012)]
    if style == "curly":
        return [cap(0.36, -0.3, -0.6, 0.035).transformed(np.eye(3), [-0.008, 0, 0.01])]
    if style == "bob":
        return [cap(0.38, -0.6, -0.8, 0.018)]
    if style == "bun":
        return [cap(0.38, -0.2, -0.55, 0.01), ellipsoid((0.045, 0.05, 0.045), rings=5, seg=8).transformed(
            np.eye(3), [-rx - 0.015, 0, rz * 0.45])]
    if style == "long":
        return [cap(0.38, -0.45, -0.75, 0.016),
                box([-0.06, 0, -rz - 0.03], (0.045, ry * 0.98, 0.14))]
    raise ValueError(f"unknown hair style {style!r} (expected one of {HAIR_STYLES})")
