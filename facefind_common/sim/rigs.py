"""The two simulated rigs of the paper: the arm-mounted camera (4.1) and the PTZ camera (4.2).

A rig = a Scene (pybullet client + person + room) + a camera that a pose dict moves. Conventions (world
frame: z up, floor z = 0, person at +X facing -X):

arm: pose {"y", "z", "theta"}. The camera's optical centre is at (0, y, z); it looks along
    (cos theta, 0, sin theta), so theta = 0 looks at the person horizontally and positive theta tilts up;
    image up is (-sin theta, 0, cos theta) (no roll). An xArm6 (pybullet_data xarm/xarm6_robot.urdf) on
    the floor 0.40 m behind the camera carries it on a 0.04 m bracket on its flange; each pose is reached
    by inverse kinematics and the frame is rendered from the pose forward kinematics gives back.
ptz: pose {"pan", "tilt"}. The camera's optical centre is fixed on a tripod at (0, 0, 1.1); it looks along
    (cos tilt cos pan, cos tilt sin pan, sin tilt): pan positive turns left (towards +Y), tilt positive up.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from facefind_common.core.grid import PoseGrid, arm_grid, ptz_grid
from facefind_common.sim.kinematics import URDF, IKConfig, XArm6
from facefind_common.sim.persons import FACE_SIZE, head_size, person_spec
from facefind_common.sim.randomise import SceneDraw
from facefind_common.sim.room import RoomConfig
from facefind_common.sim.scene import Camera, Light, Placement, RenderedFrame, Scene

# Two captures per person (the paper's train and test images) differ in light, the person's arms, a small
# step and turn, and the wall colour (room.py).
LIGHTS = (
    Light(direction=(-1.0, 0.4, 1.6)),
    Light(direction=(-0.6, -0.9, 1.2), colour=(1.0, 0.93, 0.82), ambient=0.55, diffuse=0.45),
)
VARIANT_STEP = ((0.0, 0.0, 0.0), (0.10, 0.08, 0.12))  # dx (m), dy (m), yaw (rad)

# IK solutions by (arm geometry, pose), shared by every arm rig in the process: the solver starts from fixed
# seeds, so the answer depends on nothing else, and a capture over 24 persons solves each pose once.
_IK_CACHE: dict[tuple, tuple[np.ndarray, float, float]] = {}


def _lit(variant: int, draw: SceneDraw | None) -> tuple[Light, RoomConfig]:
    """The variant's light and room, randomised by a draw."""
    if draw is None:
        return LIGHTS[variant], RoomConfig()
    return draw.light(LIGHTS[variant]), draw.room(RoomConfig())


def _jittered(where: Placement, draw: SceneDraw | None) -> Placement:
    if draw is None:
        return where
    return replace(where, x=where.x + draw.person_dx, y=where.y + draw.person_dy, yaw=where.yaw + draw.person_dyaw)


def face_height(spec: dict, face_size: float) -> float:
    """Height of the face photo's centre above the floor (m), head upright."""
    hs = head_size(face_size)
    return spec["height"] - hs["height"] / 2 - 0.02


@dataclass(frozen=True)
class ArmRigConfig:
    width: int = 320
    height: int = 240
    # 35 deg vertical (45.6 deg horizontal at 320x240, focal 380.6 px): narrow enough that a face ~3 m away
    # is >= 35 px, wide enough that the low poses show feet and knees.
    fov_v_deg: float = 35.0
    base_position: tuple[float, float, float] = (-0.40, 0.0, 0.0)
    tool_offset: float = 0.04  # m from the flange to the optical centre, along the flange normal
    face_size: float = FACE_SIZE
    face_px: int = 64
    arm_visuals: bool = False  # True only to check what the camera would see of the arm (bench/sim.py)
    # Persons stand where the lowest camera (z = 0.1) sees their face at this elevation: the Haar cascade
    # misses faces seen from more than ~40 deg below.
    elevation_deg: tuple[float, float] = (31.0, 34.0)
    lateral: float = 0.25  # +- m
    ik: IKConfig = field(default_factory=IKConfig)


@dataclass(frozen=True)
class PtzRigConfig:
    width: int = 780
    height: int = 480
    fov_v_deg: float = 32.0  # 49 deg horizontal at 780x480, about the EVI-D70's widest zoom (48 deg)
    mount: tuple[float, float, float] = (0.0, 0.0, 1.1)  # tripod; pan/tilt rotate about this point
    distance: tuple[float, float] = (2.6, 3.4)  # m from the mount to the person's feet along X
    lateral: float = 0.5  # +- m
    face_size: float = FACE_SIZE
    face_px: int = 96


def _check_variant(variant: int) -> None:
    if variant not in (0, 1):
        raise ValueError(f"variant must be 0 or 1, got {variant!r}")


def _check_pose(grid: PoseGrid, pose: dict[str, float]) -> tuple[float, ...]:
    names = grid.axis_names
    if not isinstance(pose, dict) or set(pose) != set(names):
        raise ValueError(f"{grid.rig} pose needs exactly the keys {names}, got {pose!r}")
    values = []
    for axis in grid.axes:
        v = float(pose[axis.name])
        lo, hi = min(axis.start, axis.stop), max(axis.start, axis.stop)
        if not math.isfinite(v) or v < lo - 1e-6 or v > hi + 1e-6:
            raise ValueError(f"{grid.rig} pose {axis.name}={v!r} outside [{lo:.6g}, {hi:.6g}] {axis.unit}")
        values.append(v)
    return tuple(values)


def _nearest(grid: PoseGrid, pose: dict[str, float]) -> dict[str, float]:
    index = tuple(int(np.clip(round((pose[a.name] - a.start) / a.step), 0, a.count - 1)) for a in grid.axes)
    return grid.pose(index)


class _Rig:
    name: str
    grid: PoseGrid
    scene: Scene
    placement: Placement
    spec: dict
    variant: int

    @property
    def width(self) -> int:
        return self.scene.camera.width

    @property
    def height(self) -> int:
        return self.scene.camera.height

    def _info(self) -> dict:
        return {"rig": self.name, "person": self.spec, "variant": self.variant,
                "placement": asdict(self.placement), "light": self.scene.light.to_dict(),
                "room": self.scene.room.to_dict(), **self.scene.camera.to_dict(),
                "renderer": "pybullet ER_TINY_RENDERER (person) + room.py backdrop", "grid": self.grid.to_dict()}

    def close(self) -> None:
        self.scene.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ArmRig(_Rig):
    name = "arm"

    def __init__(self, person: int, variant: int = 0, config: ArmRigConfig = ArmRigConfig(),
                 draw: SceneDraw | None = None):
        _check_variant(variant)
        self.config = c = config
        self.grid = arm_grid()
        self.spec = person_spec(person)
        self.variant = variant
        self.draw = draw  # domain randomisation (randomise.py); None = the fixed scene
        self.scene = Scene(Camera(c.width, c.height, c.fov_v_deg), *_lit(variant, draw), variant)
        try:
            self.placement = self._placement()
            self.scene.add_person(self.spec, self.placement, c.face_size, c.face_px, draw)
            self.arm = XArm6(self.scene.client, c.base_position, (0, 0, 0, 1), c.tool_offset, c.arm_visuals, c.ik)
        except BaseException:
            self.scene.close()
            raise

    def _placement(self) -> Placement:
        c, s = self.config, self.spec
        lo, hi = c.elevation_deg
        elevation = math.radians(lo + (hi - lo) * s["distance_u"])
        low_z = self.grid.axes[1].start
        distance = (face_height(s, c.face_size) - low_z) / math.tan(elevation)
        dx, dy, yaw = VARIANT_STEP[self.variant]
        mid_z = (self.grid.axes[1].start + self.grid.axes[1].stop) / 2
        # Looking down at the rig, half way: people facing a camera on the floor tilt their head down.
        pitch = 0.5 * math.atan2(face_height(s, c.face_size) - mid_z, distance)
        return _jittered(Placement(x=distance + dx, y=c.lateral * s["lateral_u"] + dy, yaw=yaw, head_pitch=pitch,
                                   arm_pose=self.variant), self.draw)

    @staticmethod
    def camera_rotation(theta: float) -> np.ndarray:
        """Target rotation of the tool frame: columns x = -image up, y, z = forward."""
        forward = np.array([math.cos(theta), 0.0, math.sin(theta)])
        up = np.array([-math.sin(theta), 0.0, math.cos(theta)])
        return np.stack([-up, np.cross(forward, -up), forward], axis=1)

    def _solve(self, pose: dict[str, float]) -> tuple[np.ndarray, float, float]:
        y, z, theta = _check_pose(self.grid, pose)
        c = self.config
        key = (c.base_position, c.tool_offset, c.ik, round(y, 9), round(z, 9), round(theta, 9))
        hit = _IK_CACHE.get(key)
        if hit is None:
            if len(_IK_CACHE) > 100_000:
                _IK_CACHE.clear()
            hit = self.arm.solve(np.array([0.0, y, z]), self.camera_rotation(theta))
            _IK_CACHE[key] = hit
        return hit

    def face_pose(self, z_index: int = 2) -> dict[str, float]:
        """The grid pose at height index z_index that best centres the face (nearest y and theta)."""
        face = self.scene.face_centre
        z = self.grid.axes[1].values[z_index]
        theta = math.atan2(face[2] - z, face[0])
        return _nearest(self.grid, {"y": face[1], "z": z, "theta": theta})

    def joints(self, pose: dict[str, float]) -> np.ndarray:
        return self._solve(pose)[0].copy()

    def pose_error(self, pose: dict[str, float]) -> tuple[float, float]:
        """IK residual of the camera at this pose: (position m, orientation rad)."""
        _, ep, er = self._solve(pose)
        return ep, er

    def view(self, pose: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Achieved (eye, forward, up) of the camera at this pose, from forward kinematics."""
        q, _, _ = self._solve(pose)
        self.arm.set_joints(q)
        eye, R = self.arm.tool_pose()
        if self.draw is not None and self.draw.camera_dz:
            eye = eye + np.array([0.0, 0.0, self.draw.camera_dz])
        return eye, R[:, 2], -R[:, 0]

    def render(self, pose: dict[str, float]) -> RenderedFrame:
        return self.scene.render(*self.view(pose))

    def camera_info(self) -> dict:
        c = self.config
        return {**self._info(), "mount": {
            "kind": "xArm6 end effector", "urdf": f"pybullet_data/{URDF}", "base_position": list(c.base_position),
            "tool_link": "link6", "tool_offset_m": c.tool_offset,
            "pose": "optical centre (0, y, z); forward (cos theta, 0, sin theta); up (-sin theta, 0, cos theta)",
            "rendered_from": "forward kinematics of the IK solution (pose_error gives the residual)",
        }}


class PtzRig(_Rig):
    name = "ptz"

    def __init__(self, person: int, variant: int = 0, config: PtzRigConfig = PtzRigConfig(),
                 draw: SceneDraw | None = None):
        _check_variant(variant)
        if draw is not None and draw.camera_dz:
            config = replace(config, mount=(config.mount[0], config.mount[1], config.mount[2] + draw.camera_dz))
        self.config = c = config
        self.grid = ptz_grid()
        self.spec = person_spec(person)
        self.variant = variant
        self.draw = draw  # domain randomisation (randomise.py); None = the fixed scene
        self.scene = Scene(Camera(c.width, c.height, c.fov_v_deg), *_lit(variant, draw), variant)
        try:
            self.placement = self._placement()
            self.scene.add_person(self.spec, self.placement, c.face_size, c.face_px, draw)
        except BaseException:
            self.scene.close()
            raise

    def _placement(self) -> Placement:
        c, s = self.config, self.spec
        lo, hi = c.distance
        dx, dy, yaw = VARIANT_STEP[self.variant]
        distance = lo + (hi - lo) * s["distance_u"]
        pitch = math.atan2(face_height(s, c.face_size) - c.mount[2], distance)  # < 0: the face looks up at the camera
        return _jittered(Placement(x=c.mount[0] + distance + dx, y=c.lateral * s["lateral_u"] + dy, yaw=yaw,
                                   head_pitch=0.5 * pitch, arm_pose=self.variant), self.draw)

    def view(self, pose: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pan, tilt = _check_pose(self.grid, pose)
        forward = np.array([math.cos(tilt) * math.cos(pan), math.cos(tilt) * math.sin(pan), math.sin(tilt)])
        up = np.array([-math.sin(tilt) * math.cos(pan), -math.sin(tilt) * math.sin(pan), math.cos(tilt)])
        return np.asarray(self.config.mount, float), forward, up

    def render(self, pose: dict[str, float]) -> RenderedFrame:
        return self.scene.render(*self.view(pose))

    def pose_error(self, pose: dict[str, float]) -> tuple[float, float]:
        _check_pose(self.grid, pose)
        return 0.0, 0.0

    def face_pose(self) -> dict[str, float]:
        """The grid pose that best centres the face (nearest pan and tilt)."""
        d = self.scene.face_centre - np.asarray(self.config.mount)
        return _nearest(self.grid, {"pan": math.atan2(d[1], d[0]), "tilt": math.atan2(d[2], math.hypot(d[0], d[1]))})

    def camera_info(self) -> dict:
        return {**self._info(), "mount": {
            "kind": "pan-tilt head on a tripod", "position": list(self.config.mount),
            "pose": "forward (cos tilt cos pan, cos tilt sin pan, sin tilt); pan + = left (+Y), tilt + = up",
        }}


def make_rig(rig: str, person: int, variant: int = 0, width: int | None = None,
             height: int | None = None, draw: SceneDraw | None = None) -> ArmRig | PtzRig:
    """A rig showing person `person` (0..N_PERSONS-1) in capture `variant` (0 or 1); width/height override
    the rig's frame size (the vertical field of view stays); `draw` randomises light, room, camera height
    and the person's step (randomise.py)."""
    size = {k: v for k, v in (("width", width), ("height", height)) if v is not None}
    for k, v in size.items():
        if not isinstance(v, int) or v < 16:
            raise ValueError(f"{k} must be an int >= 16, got {v!r}")
    if rig == "arm":
        return ArmRig(person, variant, ArmRigConfig(**size), draw)
    if rig == "ptz":
        return PtzRig(person, variant, PtzRigConfig(**size), draw)
    raise ValueError(f"unknown rig {rig!r} (expected 'arm' or 'ptz')")
