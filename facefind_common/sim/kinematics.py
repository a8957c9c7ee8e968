"""The xArm6 that carries the arm rig's camera: inverse kinematics to a camera pose, forward kinematics back.

pybullet's calculateInverseKinematics alone left residuals of up to 5 cm on this workspace (a trial on a
1-in-3 subsample of the grid, 6 restarts), so its answer is only the first seed: each seed is refined by
damped least squares on pybullet's own Jacobian (p.calculateJacobian) until the tool point is within 1e-6.
Seeds are fixed (pybullet's guess from a fixed posture, then a fixed list), not the previous solution, so
the achieved pose is a pure function of the target pose: the same pose always renders the same frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data

URDF = "xarm/xarm6_robot.urdf"


@dataclass(frozen=True)
class IKConfig:
    iterations: int = 40
    damping: float = 1e-3  # lambda of damped least squares, near the solution
    damping_far: float = 1e-2  # while the error is still > 5 cm / rad
    max_step: float = 0.5  # rad, per joint-vector update
    tol_pos: float = 1e-6  # m
    tol_rot: float = 1e-6  # rad
    accept_pos: float = 1e-4  # a seed's answer is final when below these
    accept_rot: float = 1e-3


# Seeds, tried in order after pybullet's guess: elbow-up postures with the wrist bent up, straight and down
# (the near-straight wrist ones catch poses close to the wrist singularity, joint5 ~ 0).
SEEDS = (
    (0.0, -0.5, -0.5, 0.0, 1.0, 0.0),
    (0.0, -0.2, -0.6, 0.0, -0.2, 0.0),
    (0.0, -0.1, -0.9, 3.1, -0.2, 0.0),
    (0.0, 0.3, -1.5, 0.0, 1.2, 0.0),
    (0.0, 0.0, -1.0, 0.0, -1.0, 0.0),
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (0.8, -0.3, -0.8, 0.0, 1.0, 0.0),
    (-0.8, -0.3, -0.8, 0.0, 1.0, 0.0),
)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis * angle of a rotation matrix (log map)."""
    c = (np.trace(R) - 1.0) / 2.0
    angle = math.acos(max(-1.0, min(1.0, c)))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * v
    if angle > math.pi - 1e-6:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        axis = np.sqrt(np.maximum(0.0, (np.diag(R) + 1.0) / 2.0))
        k = int(np.argmax(axis))
        axis = (R[:, k] + np.eye(3)[:, k]) / (2.0 * axis[k])
        return angle * axis / np.linalg.norm(axis)
    return v * angle / (2.0 * math.sin(angle))


class XArm6:
    """The arm in one pybullet client. The tool point is `tool_offset` m along link6's z (the flange normal)."""

    def __init__(self, client: int, base_position, base_orientation, tool_offset: float, visuals: bool,
                 config: IKConfig = IKConfig()):
        self.client = client
        self.config = config
        self.tool_offset = tool_offset
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        # Without visuals the arm still has its kinematics but costs the renderer nothing: its ~50k
        # triangles add ~10 ms to every 320x240 frame although the camera never sees them.
        flags = 0 if visuals else p.URDF_IGNORE_VISUAL_SHAPES
        self.body = p.loadURDF(URDF, list(base_position), list(base_orientation), useFixedBase=True, flags=flags,
                               physicsClientId=client)
        n = p.getNumJoints(self.body, physicsClientId=client)
        self.joints = [j for j in range(n)
                       if p.getJointInfo(self.body, j, physicsClientId=client)[2] == p.JOINT_REVOLUTE]
        self.ee_link = n - 1  # link6
        info = [p.getJointInfo(self.body, j, physicsClientId=client) for j in self.joints]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])

    def set_joints(self, q: np.ndarray) -> None:
        for j, v in zip(self.joints, q, strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)

    def tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation matrix of the tool point, from forward kinematics."""
        ls = p.getLinkState(self.body, self.ee_link, computeForwardKinematics=True, physicsClientId=self.client)
        R = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        return np.asarray(ls[4]) + R[:, 2] * self.tool_offset, R

    def _dls(self, pos: np.ndarray, R: np.ndarray, seed) -> tuple[np.ndarray, float, float]:
        c = self.config
        q = np.array(seed, float)
        zeros = [0.0] * len(q)
        for _ in range(c.iterations):
            self.set_joints(q)
            pa, Ra = self.tool_pose()
            e = np.concatenate([pos - pa, rotation_vector(R @ Ra.T)])
            if np.linalg.norm(e[:3]) < c.tol_pos and np.linalg.norm(e[3:]) < c.tol_rot:
                break
            jl, ja = p.calculateJacobian(self.body, self.ee_link, [0.0, 0.0, self.tool_offset], list(q), zeros,
                                         zeros, physicsClientId=self.client)
            J = np.vstack([np.asarray(jl), np.asarray(ja)])
            lam = c.damping if np.linalg.norm(e) < 0.05 else c.damping_far
            dq = J.T @ np.linalg.solve(J @ J.T + lam * lam * np.eye(6), e)
            norm = np.linalg.norm(dq)
            if norm > c.max_step:
                dq *= c.max_step / norm
            q = np.clip(q + dq, self.lower, self.upper)
        self.set_joints(q)
        pa, Ra = self.tool_pose()
        return q, float(np.linalg.norm(pos - pa)), float(np.linalg.norm(rotation_vector(R @ Ra.T)))

    def pybullet_guess(self, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """pybullet's own IK (fast, C++) from the home posture: a good seed, not a final answer."""
        self.set_joints(np.array(SEEDS[0]))
        flange = pos - R[:, 2] * self.tool_offset
        q = p.calculateInverseKinematics(self.body, self.ee_link, list(flange), _quat(R), maxNumIterations=100,
                                         residualThreshold=1e-6, physicsClientId=self.client)
        return np.clip(np.asarray(q[:len(self.joints)]), self.lower, self.upper)

    def solve(self, pos: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Joint angles placing the tool at (pos, R), and the residual (m, rad). Leaves the arm there."""
        best = None
        for seed in (self.pybullet_guess(pos, R), *SEEDS):
            q, ep, er = self._dls(pos, R, seed)
            if best is None or ep + 0.1 * er < best[1] + 0.1 * best[2]:
                best = (q, ep, er)
            if ep < self.config.accept_pos and er < self.config.accept_rot:
                break
        q, ep, er = best
        self.set_joints(q)
        return q, ep, er


def _quat(R: np.ndarray) -> list[float]:
    """Rotation matrix -> pybullet quaternion (x, y, z, w)."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return [x, y, z, w]
