"""The room around the person: a textured box (floor, walls, ceiling) painted behind pybullet's frame.

Why not pybullet quads: TinyRenderer spends ~150-230 ns on every pixel a triangle covers (measured: a
quad filling a 320x240 frame took 16-22 ms against 3 ms for an empty frame), so a room of quads would
triple the cost of a frame. Painting it here takes ~2 ms at 320x240 (bench/sim.py). Each room face is a
plane, so its image is its texture through a homography: OpenCV's warpPerspective paints it, inside the
face's polygon (the rectangle clipped to the view frustum and projected). pybullet draws the person (and
anything else) and leaves background pixels with segmentation id -1; those get the room. The camera model
is pybullet's (vertical FOV, pixel centres), which tests/test_sim.py checks against a pybullet-rendered
floor.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

TILE = 512  # texture size (px) of each room face

FLOOR, CEILING, BACK, FRONT, LEFT, RIGHT = range(6)


@dataclass(frozen=True)
class RoomConfig:
    x_back: float = 5.5  # back wall, behind the person
    x_front: float = -2.5  # wall behind the cameras
    half_width: float = 4.0  # side walls at y = +-half_width
    ceiling: float = 3.0
    floor_colour: tuple[float, float, float] = (0.60, 0.53, 0.44)
    wall_colours: tuple[tuple[float, float, float], ...] = ((0.80, 0.78, 0.72), (0.64, 0.72, 0.76))  # per variant
    ceiling_colour: tuple[float, float, float] = (0.92, 0.92, 0.90)
    floor_tile: float = 0.5  # m
    photo_seed: int = -1  # >= 0: walls and floor from real photographs drawn with this seed (textures.py)

    def to_dict(self) -> dict:
        return asdict(self)


def floor_texture(cfg: RoomConfig, seed: int) -> np.ndarray:
    """Tiles with per-tile brightness jitter and faint grout: depth cues without edges strong enough to keep
    the Haar cascade busy (dark grout lines made it ~1.5-2x slower on floor views in a trial)."""
    rng = np.random.default_rng(seed)
    length = cfg.x_back - cfg.x_front
    tiles_u = max(1, round(length / cfg.floor_tile))
    tiles_v = max(1, round(2 * cfg.half_width / cfg.floor_tile))
    shade = 1.0 + rng.uniform(-0.05, 0.05, size=(tiles_v, tiles_u))
    img = cv2.resize(shade.astype(np.float32), (TILE, TILE), interpolation=cv2.INTER_NEAREST)
    u = (np.arange(TILE) * tiles_u / TILE) % 1.0
    v = (np.arange(TILE) * tiles_v / TILE) % 1.0
    grout = (u[None, :] < 0.06) | (v[:, None] < 0.06)
    img = np.where(grout, img * 0.88, img)
    return img[:, :, None] * np.asarray(cfg.floor_colour, np.float32)[None, None, :]


def wall_texture(colour, seed: int, height: float) -> np.ndarray:
    """Plaster blotches and a dark skirting board along the floor."""
    rng = np.random.default_rng(seed)
    blotch = cv2.resize(rng.normal(0.0, 1.0, size=(6, 12)).astype(np.float32), (TILE, TILE),
                        interpolation=cv2.INTER_CUBIC)
    img = (1.0 + 0.04 * blotch)[:, :, None] * np.asarray(colour, np.float32)[None, None, :]
    skirting = int(TILE * (1.0 - 0.10 / height))  # rows below z = 0.10 m (row 0 is the top)
    img[skirting:] = np.asarray(colour, np.float32) * 0.45
    return img


PHOTO_PX_PER_M = 128  # photo walls: texture resolution (the back wall is 8 m x 3 m: 1024 x 384 px)


def photo_tiles(cfg: RoomConfig, wall_colour, frames) -> list[np.ndarray]:
    """Floor, ceiling and walls textured from real photographs (textures.py), drawn from cfg.photo_seed;
    the wall colour (with its randomised shift) tints the walls. Sized by each face's size in metres."""
    from facefind_common.sim import textures

    rng = np.random.default_rng(cfg.photo_seed)
    floor_colour = np.asarray(cfg.floor_colour) * rng.uniform(0.7, 1.3, 3)
    tiles = []
    for k, (_, a, b) in enumerate(frames):
        wa, hb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        size = (max(16, int(wa * PHOTO_PX_PER_M)), max(16, int(hb * PHOTO_PX_PER_M)))
        if k == FLOOR:
            size = (size[0] * 3 // 4, size[1] * 3 // 4)
            tiles.append(textures.floor_photo_texture(rng, size, wa, np.clip(floor_colour, 0.05, 1.0)))
        elif k == CEILING:
            tiles.append(np.ones((16, 16, 3), np.float32) * np.asarray(cfg.ceiling_colour))
        else:
            tint = np.clip(np.asarray(wall_colour) * rng.uniform(0.8, 1.2, 3), 0.05, 1.0)
            tiles.append(textures.wall_photo_texture(rng, size, hb, wa, tint))
    return tiles


def _face_frames(c: RoomConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per face: origin O and edge vectors A, B, so its points are O + s A + t B for s, t in [0, 1].

    Texture column s runs along A, texture row (1 - t) up B. A x B points into the room, towards whoever
    looks at the face, so textures read unmirrored from inside and A x B is the face's lit normal.
    """
    x0, x1, w, h = c.x_front, c.x_back, c.half_width, c.ceiling
    v = np.array
    return [
        (v([x0, -w, 0.0]), v([x1 - x0, 0, 0]), v([0, 2 * w, 0])),  # floor, normal +Z
        (v([x0, w, h]), v([x1 - x0, 0, 0]), v([0, -2 * w, 0])),  # ceiling, normal -Z
        (v([x1, w, 0.0]), v([0, -2 * w, 0]), v([0, 0, h])),  # back wall, normal -X
        (v([x0, -w, 0.0]), v([0, 2 * w, 0]), v([0, 0, h])),  # front wall, normal +X
        (v([x0, w, 0.0]), v([x1 - x0, 0, 0]), v([0, 0, h])),  # left wall (+Y), normal -Y
        (v([x1, -w, 0.0]), v([x0 - x1, 0, 0]), v([0, 0, h])),  # right wall (-Y), normal +Y
    ]


def _clip(poly: list[tuple[float, float, float]], normal: tuple[float, float, float],
          offset: float) -> list[tuple[float, float, float]]:
    """Sutherland-Hodgman: keep the part of a convex polygon with normal . p >= offset.

    Plain floats: the polygons have 4-8 vertices, where numpy's per-call overhead dominates.
    """
    nx, ny, nz = normal
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        da = nx * a[0] + ny * a[1] + nz * a[2] - offset
        db = nx * b[0] + ny * b[1] + nz * b[2] - offset
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            r = da / (da - db)
            out.append((a[0] + (b[0] - a[0]) * r, a[1] + (b[1] - a[1]) * r, a[2] + (b[2] - a[2]) * r))
    return out


class Backdrop:
    """Paints the room for one camera size; `paint` takes the camera's pose each frame."""

    NEAR = 0.01  # m, clip plane for the face polygons
    GUARD = 1.5  # clip polygons to a frustum this much wider than the view, keeping pixel coords small

    def __init__(self, cfg: RoomConfig, width: int, height: int, fov_v_deg: float, light_direction,
                 light_colour, ambient: float, diffuse: float, variant: int):
        self.cfg = cfg
        self.width, self.height = width, height
        self.f = (height / 2) / math.tan(math.radians(fov_v_deg) / 2)
        self.frames = _face_frames(cfg)
        self.tiles = self._tiles(light_direction, light_colour, ambient, diffuse, variant)
        self.labels = np.empty((height, width), np.uint8)  # face id per pixel of the last paint
        tan_x = (width / 2) / self.f * self.GUARD
        tan_y = (height / 2) / self.f * self.GUARD
        # Clip planes in camera coordinates (x right, y up, z forward): normal . p >= offset.
        self._planes = [((0.0, 0.0, 1.0), self.NEAR)] + [
            (tuple(float(x) for x in np.array(n) / np.linalg.norm(n)), 0.0)
            for n in ([1, 0, tan_x], [-1, 0, tan_x], [0, 1, tan_y], [0, -1, tan_y])]
        self._plane_normals = np.array([n for n, _ in self._planes])
        self._plane_offsets = np.array([o for _, o in self._planes])
        self._corners = np.array([[o, o + a, o + a + b, o + b] for o, a, b in self.frames])  # (6, 4, 3)

    def _tiles(self, light_direction, light_colour, ambient, diffuse, variant) -> list[np.ndarray]:
        c = self.cfg
        wall = c.wall_colours[variant]
        if c.photo_seed >= 0:
            tiles = photo_tiles(c, wall, self.frames)
        else:
            tiles = [floor_texture(c, 11), np.ones((TILE, TILE, 3), np.float32) * np.asarray(c.ceiling_colour),
                     wall_texture(wall, 23 + variant, c.ceiling), wall_texture(wall, 29, c.ceiling),
                     wall_texture(wall, 31, c.ceiling), wall_texture(wall, 37, c.ceiling)]
        light = np.asarray(light_direction, float)
        light = light / np.linalg.norm(light)
        out = []
        for tile, (_, a, b) in zip(tiles, self.frames, strict=True):
            normal = np.cross(a, b)
            normal = normal / np.linalg.norm(normal)
            # Lambert, as TinyRenderer lights the person (ambient + diffuse * max(0, n.l), times light colour).
            shade = ambient + diffuse * max(0.0, float(normal @ light))
            out.append(np.clip(tile * shade * np.asarray(light_colour) * 255, 0, 255).astype(np.uint8))
        return out

    def paint(self, rgb: np.ndarray, background: np.ndarray, eye, forward, up) -> None:
        """Write the room into rgb (H, W, 3) uint8 where background (H, W, bool) is set."""
        fw = np.asarray(forward, float)
        upv = np.asarray(up, float)
        right = np.array([fw[1] * upv[2] - fw[2] * upv[1], fw[2] * upv[0] - fw[0] * upv[2],
                          fw[0] * upv[1] - fw[1] * upv[0]])  # forward x up (np.cross is slow on 3-vectors)
        world_to_cam = np.stack([right, upv, fw])  # rows: camera x (right), y (up), z (forward)
        eye = np.asarray(eye, float)
        K = np.array([[self.f, 0, self.width / 2 - 0.5], [0, -self.f, self.height / 2 - 0.5], [0, 0, 1]])
        labels = self.labels
        labels.fill(255)
        polys = []
        cam = (self._corners - eye) @ world_to_cam.T  # (6 faces, 4 corners, 3)
        # Signed distance of every corner to every clip plane: skip faces wholly outside one plane, and
        # clip only against planes that cut the face (a clipped face stays inside the others).
        dist = cam @ self._plane_normals.T - self._plane_offsets  # (6, 4, 5)
        inside = dist >= 0
        for k in range(len(self.frames)):
            if not inside[k].any(axis=0).all():
                continue
            poly = [tuple(v) for v in cam[k]]
            for j in np.flatnonzero(~inside[k].all(axis=0)):
                poly = _clip(poly, self._planes[j][0], self._planes[j][1])
                if len(poly) < 3:
                    break
            if len(poly) < 3:
                continue
            pix = np.asarray(poly) @ K.T
            pix = pix[:, :2] / pix[:, 2:3]
            pts = np.round(pix * 16).astype(np.int32)
            cv2.fillConvexPoly(labels, pts, k, lineType=cv2.LINE_8, shift=4)
            # The outline too, so neighbouring faces leave no unpainted seam between them.
            cv2.polylines(labels, [pts], True, k, thickness=1, lineType=cv2.LINE_8, shift=4)
            polys.append((k, pix))
        bg = background.view(np.uint8) if background.dtype == bool else background.astype(np.uint8)
        for k, pix in polys:
            x0, y0 = np.floor(pix.min(0)).astype(int) - 1
            x1, y1 = np.ceil(pix.max(0)).astype(int) + 2
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, self.width), min(y1, self.height)
            if x1 <= x0 or y1 <= y0:
                continue
            mask = cv2.compare(labels[y0:y1, x0:x1], k, cv2.CMP_EQ)  # 0 / 255
            mask = cv2.multiply(mask, bg[y0:y1, x0:x1])  # 0 / 255 where also background
            if not cv2.countNonZero(mask):
                continue
            origin, a, b = self.frames[k]
            # Texel (col, row) -> world point -> camera -> pixel, shifted into the ROI.
            th, tw = self.tiles[k].shape[:2]
            T = np.column_stack([a / (tw - 1), -b / (th - 1), origin + b - eye])
            H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]]) @ K @ world_to_cam @ T
            roi = cv2.warpPerspective(self.tiles[k], H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE)
            cv2.copyTo(roi, mask, rgb[y0:y1, x0:x1])  # in place: the slice is a view OpenCV writes through

    def render(self, eye, forward, up) -> np.ndarray:
        """The room alone (no person), for tests and figures."""
        out = np.zeros((self.height, self.width, 3), np.uint8)
        self.paint(out, np.ones((self.height, self.width), bool), eye, forward, up)
        return out
