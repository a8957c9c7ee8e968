"""A pybullet world to render: one DIRECT client, a person (and what a randomisation adds), the room behind
them, and the renderer call.

World frame: z up, floor at z = 0, cameras near the origin looking along +X, the person standing at +X
facing the camera (-X), back wall behind them. Every body is static and visual-only (no collision
shapes, no stepping): the sim only renders. pybullet (ER_TINY_RENDERER) draws the person; the room is
painted into the pixels pybullet leaves empty (room.py says why).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import tempfile
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p

from facefind_common.sim.persons import PARTS, Placement, head_size, tinted_face
from facefind_common.sim.room import Backdrop, RoomConfig
from facefind_common.sim.textures import cache_dir

# A part counts as visible when it covers at least this fraction of the frame (76 px at 320x240).
MIN_PART_FRACTION = 1e-3


@dataclass(frozen=True)
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    parts: int  # bit i set = PARTS[i] covers >= MIN_PART_FRACTION of the frame

    def part_names(self) -> list[str]:
        return [name for i, name in enumerate(PARTS) if self.parts >> i & 1]


@dataclass(frozen=True)
class Light:
    """Arguments of getCameraImage's built-in light. direction points from the scene towards the light."""

    direction: tuple[float, float, float]
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05

    def to_dict(self) -> dict:
        return {"direction": list(self.direction), "colour": list(self.colour), "ambient": self.ambient,
                "diffuse": self.diffuse, "specular": self.specular}


# ---------------------------------------------------------------------------------------------------------
# Textures: PNG files that p.loadTexture reads. Content-addressed names + atomic rename make them safe to
# build from several processes at once (both writers produce the same bytes; os.replace is atomic).


def texture_file(name: str, rgb: np.ndarray) -> str:
    digest = hashlib.sha1(str(rgb.shape).encode() + rgb.tobytes()).hexdigest()[:16]
    folder = cache_dir()
    path = folder / f"{name}-{digest}.png"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}-", suffix=".png")
        os.close(fd)
        try:
            if not cv2.imwrite(tmp, np.ascontiguousarray(rgb[:, :, ::-1])):
                raise OSError(f"cannot write texture {tmp}")
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    return str(path)


# ---------------------------------------------------------------------------------------------------------


def _quat_about(axis: str, angle: float) -> list[float]:
    e = {"x": [angle, 0, 0], "y": [0, angle, 0], "z": [0, 0, angle]}[axis]
    return list(p.getQuaternionFromEuler(e))


@dataclass(frozen=True)
class Camera:
    """Intrinsics shared by pybullet's projection and the room backdrop."""

    width: int
    height: int
    fov_v_deg: float
    near: float = 0.05
    far: float = 20.0

    @property
    def focal_px(self) -> float:
        return (self.height / 2) / math.tan(math.radians(self.fov_v_deg) / 2)

    @property
    def fov_h_deg(self) -> float:
        return math.degrees(2 * math.atan((self.width / 2) / self.focal_px))

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fov_v_deg": self.fov_v_deg,
                "fov_h_deg": round(self.fov_h_deg, 4), "focal_px": round(self.focal_px, 4),
                "principal_point_px": [self.width / 2, self.height / 2], "near": self.near, "far": self.far,
                "projection": "pinhole, no distortion; pybullet computeProjectionMatrixFOV(fov_v_deg, W/H)"}


class Scene:
    """One pybullet DIRECT client holding a person (and whatever a rig adds), the room backdrop, and the
    one call that renders them."""

    def __init__(self, camera: Camera, light: Light, room: RoomConfig, variant: int):
        self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not open a DIRECT client")
        self.camera = camera
        self.light = light
        self.room = room
        self.backdrop = Backdrop(room, camera.width, camera.height, camera.fov_v_deg, light.direction,
                                 light.colour, light.ambient, light.diffuse, variant)
        self._proj = p.computeProjectionMatrixFOV(camera.fov_v_deg, camera.width / camera.height, camera.near,
                                                  camera.far, physicsClientId=self.client)
        self._part_of_body: dict[int, int] = {}  # body id -> index into PARTS
        self._lut = np.full(1, -1, np.int64)
        self._textures: dict[str, int] = {}
        self.triangles = 0
        self.face_centre: np.ndarray | None = None
        self.keyed_bodies: set[int] = set()  # photo cut-outs: their KEY-coloured pixels show the room
        self.last_segmentation: np.ndarray | None = None  # (H, W) int32 body ids of the last frame, -1 = room

    # --- building -------------------------------------------------------------------------------------

    def texture(self, name: str, rgb: np.ndarray) -> int:
        path = texture_file(name, rgb)
        if path not in self._textures:
            tex = p.loadTexture(path, physicsClientId=self.client)
            if tex < 0:
                raise RuntimeError(f"pybullet could not load texture {path}")
            self._textures[path] = tex
        return self._textures[path]

    def quad(self, centre, orientation, width: float, height: float, *, texture: int | None = None,
             rgba=(1, 1, 1, 1), part: int | None = None) -> int:
        """A rectangle in its local YZ plane, seen from local +X; texture upright and unmirrored from there."""
        w, h = width / 2, height / 2
        # Viewed from +X, the viewer's right is local +Y and up is +Z.
        vertices = [[0, -w, h], [0, w, h], [0, w, -h], [0, -w, -h]]
        uvs = [[0, 1], [1, 1], [1, 0], [0, 0]]
        indices = [0, 2, 1, 0, 3, 2]
        normals = [[1, 0, 0]] * 4
        vs = p.createVisualShape(p.GEOM_MESH, vertices=vertices, indices=indices, uvs=uvs, normals=normals,
                                 rgbaColor=list(rgba), physicsClientId=self.client)
        body = self._body(vs, centre, orientation, part, triangles=2)
        if texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=self.client)
        return body

    def box(self, centre, orientation, half_extents, rgba, part: int | None = None) -> int:
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=list(rgba),
                                 physicsClientId=self.client)
        return self._body(vs, centre, orientation, part, triangles=12)

    def cylinder(self, centre, orientation, radius: float, length: float, rgba, part: int | None = None) -> int:
        vs = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=length, rgbaColor=list(rgba),
                                 physicsClientId=self.client)
        # TinyRenderer draws a cylinder as the convex hull of 2 x 32 rim points: 124 triangles.
        return self._body(vs, centre, orientation, part, triangles=124)

    def _body(self, visual: int, centre, orientation, part: int | None, triangles: int) -> int:
        if visual < 0:
            raise RuntimeError("pybullet could not create a visual shape")
        body = p.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=visual,
                                 basePosition=list(centre), baseOrientation=list(orientation),
                                 physicsClientId=self.client)
        self.triangles += triangles
        if part is not None:
            self._part_of_body[body] = part
            lut = np.full(max(self._part_of_body) + 2, -1, np.int64)
            for b, k in self._part_of_body.items():
                lut[b + 1] = k  # seg value -1 (background) -> lut[0]
            self._lut = lut
        return body

    def mesh(self, mesh, centre, orientation, *, texture: int | None = None, rgba=(1, 1, 1, 1),
             part: int | None = None) -> int:
        """A triangle mesh (body.Mesh: vertices, normals, uvs, indices) placed at centre/orientation."""
        vs = p.createVisualShape(p.GEOM_MESH, vertices=mesh.vertices.tolist(), indices=mesh.indices.tolist(),
                                 uvs=mesh.uvs.tolist(), normals=mesh.normals.tolist(), rgbaColor=list(rgba),
                                 physicsClientId=self.client)
        body = self._body(vs, centre, orientation, part, triangles=len(mesh.indices) // 3)
        if texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=self.client)
        return body

    def add_person(self, spec: dict, where: Placement, face_size: float, face_px: int, draw=None) -> None:
        """The person of `spec` standing at `where`, and what a randomisation draw (randomise.SceneDraw)
        adds around them: a lifelike body (draw.look) or a photo cut-out (draw.cutout) in place of the box
        figure, furniture, an occluder and other people (people.py). draw None: the box figure alone."""
        from facefind_common.sim import people

        if draw is not None and draw.cutout is not None:
            people.add_cutout(self, draw.cutout, where)
        elif draw is not None and draw.look is not None:
            people.add_lifelike(self, spec, draw.look, where, face_px)
        else:
            self.add_box_person(spec, where, face_size, face_px)
        if draw is not None:
            people.add_surroundings(self, draw, where)

    def add_box_person(self, spec: dict, where: Placement, face_size: float, face_px: int) -> None:
        """Primitives for the body, a skin box for the head, and the face photo on a quad on its front.

        face_px: texture size of the photo; TinyRenderer samples textures without filtering, so a texture
        near the on-screen face size aliases least.
        """
        H = spec["height"]
        b = spec["build"]
        hs = head_size(face_size)
        skin = (*spec["skin"], 1)
        P = {name: i for i, name in enumerate(PARTS)}
        base_pos = [where.x, where.y, 0.0]
        # Person's local frame: +x = the way they face. Facing the camera (-X world) is yaw pi.
        base_orn = _quat_about("z", math.pi + where.yaw)

        def put(local_pos, local_orn=(0, 0, 0, 1)):
            return p.multiplyTransforms(base_pos, base_orn, list(local_pos), list(local_orn))

        shoulder_z = H - hs["height"] - 0.06
        hip_z = 0.48 * H
        leg_y = 0.095 * b
        ankle_z = 0.08
        # Feet and legs.
        for side in (-1, 1):
            self.box(*put([0.05, side * leg_y, 0.04]), [0.13, 0.05 * b, 0.04], (*spec["shoes"], 1), P["feet"])
            length = hip_z - ankle_z
            self.cylinder(*put([0, side * leg_y, ankle_z + length / 2]), 0.07 * b, length,
                          (*spec["trousers"], 1), P["legs"])
        # Torso.
        half_t = (shoulder_z - hip_z) / 2
        self.box(*put([0, 0, hip_z + half_t]), [0.11 * b, 0.19 * b, half_t + 0.02], (*spec["shirt"], 1),
                 P["torso"])
        # Arms: a sleeve-coloured cylinder hanging from each shoulder, swung per arm_pose.
        arm_len = 0.36 * H
        swings = {0: ((0.0, 0.12), (0.0, 0.12)), 1: ((0.55, 0.10), (0.0, 0.35))}[where.arm_pose]
        for side, (forward, out) in zip((-1, 1), swings, strict=True):
            pivot = np.array([0, side * (0.19 * b + 0.05), shoulder_z - 0.02])
            # Rotate the hanging arm (-z) forward about y (negative = towards +x) and out about x.
            orn = p.getQuaternionFromEuler([side * -out, -forward, 0])
            down = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3) @ np.array([0, 0, -arm_len / 2])
            self.cylinder(*put(pivot + down, orn), 0.045 * b, arm_len, (*spec["shirt"], 1), P["arms"])
        # Neck and head, pitched together about the neck.
        neck_top = H - hs["height"]
        self.cylinder(*put([0, 0, (shoulder_z + neck_top) / 2 - 0.02]), 0.05, neck_top - shoulder_z + 0.06,
                      skin, P["head"])
        head_orn = _quat_about("y", where.head_pitch)
        neck = [0, 0, neck_top]

        def on_head(local):
            # Pose of a point given in head coordinates (origin at the neck top, z up, x forward).
            pos, orn = p.multiplyTransforms(neck, head_orn, list(local), [0, 0, 0, 1])
            return put(pos, orn)

        half_h = hs["height"] / 2
        self.box(*on_head([0, 0, half_h]), [hs["depth"] / 2, hs["width"] / 2, half_h], skin, P["head"])
        self.box(*on_head([-0.01, 0, hs["height"] - 0.02]), [hs["depth"] / 2 + 0.012, hs["width"] / 2 + 0.012, 0.04],
                 (*spec["hair"], 1), P["head"])
        face_tex = self.texture(f"face-{spec['face'].replace(':', '')}-{face_px}",
                                tinted_face(spec["face"], spec["skin"], face_px))
        face_pos, face_orn = on_head([hs["depth"] / 2 + 0.003, 0, half_h - 0.02])
        self.quad(face_pos, face_orn, hs["face"], hs["face"], texture=face_tex, part=P["face"])
        self.face_centre = np.asarray(face_pos)  # world position of the photo's centre

    # --- rendering ------------------------------------------------------------------------------------

    def render(self, eye, forward, up) -> RenderedFrame:
        """The frame seen from eye along forward (unit), image up along up (unit, orthogonal to forward)."""
        c = self.camera
        eye = np.asarray(eye, float)
        view = p.computeViewMatrix(list(eye), list(eye + np.asarray(forward, float)), list(up),
                                   physicsClientId=self.client)
        light = self.light
        _, _, rgba, _, seg = p.getCameraImage(
            c.width, c.height, view, self._proj, shadow=0, renderer=p.ER_TINY_RENDERER,
            lightDirection=list(light.direction), lightColor=list(light.colour),
            lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular, physicsClientId=self.client)
        rgb = cv2.cvtColor(np.asarray(rgba, np.uint8).reshape(c.height, c.width, 4), cv2.COLOR_RGBA2RGB)
        seg = np.asarray(seg, np.int32).reshape(c.height, c.width)
        if self.keyed_bodies:
            seg = self._unkey(rgb, seg)
        self.backdrop.paint(rgb, seg < 0, eye, forward, up)
        self.last_segmentation = seg
        return RenderedFrame(rgb, self.parts_mask(seg))

    def _unkey(self, rgb: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """TinyRenderer has no alpha: a cut-out's texture is KEY (magenta) outside its mask. Those pixels
        become background (seg -1) so the room is painted there; shading keeps green near 0 and red, blue
        well above it, which no pixel inside a mask has (people.KEY_GREEN_MAX)."""
        from facefind_common.sim.people import is_key

        on = np.isin(seg, list(self.keyed_bodies))
        if not on.any():
            return seg
        keyed = on & is_key(rgb)
        if keyed.any():
            seg = seg.copy()
            seg[keyed] = -1
        return seg

    def parts_mask(self, seg: np.ndarray) -> int:
        lut = self._lut
        counts = np.bincount(seg.ravel() + 1, minlength=len(lut))[:len(lut)]  # [0] = background (-1)
        # lut -1 (a body that is no part) lands in bin 0, which is dropped.
        per_part = np.bincount(lut + 1, weights=counts, minlength=len(PARTS) + 1)[1:]
        bits = np.flatnonzero(per_part >= MIN_PART_FRACTION * seg.size)
        return int(sum(1 << int(i) for i in bits))

    def __del__(self):
        with contextlib.suppress(Exception):  # at interpreter exit the pybullet module may be gone already
            self.close()

    def close(self) -> None:
        if getattr(self, "client", -1) >= 0:
            with contextlib.suppress(p.error):  # already gone (e.g. interpreter shutdown)
                p.disconnect(physicsClientId=self.client)
            self.client = -1
