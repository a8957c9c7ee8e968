"""Simulated rigs: frames, determinism, variants, the detector on rendered faces, parts, IK, bad input."""

from __future__ import annotations

import json
import math
import multiprocessing as mp

import numpy as np
import pybullet as p
import pytest

from facefind_common.core.mdp import FaceDetector, is_success
from facefind_common.sim import N_PERSONS, PARTS, make_rig, person_spec
from facefind_common.sim.room import FLOOR

FACE, FEET, LEGS = (1 << PARTS.index(n) for n in ("face", "feet", "legs"))


@pytest.fixture(scope="module")
def detector():
    return FaceDetector()


@pytest.fixture(scope="module")
def arm():
    rig = make_rig("arm", 3)
    yield rig
    rig.close()


@pytest.fixture(scope="module")
def ptz():
    rig = make_rig("ptz", 3)
    yield rig
    rig.close()


def neighbours(rig, pose, radius=1):
    """Grid poses within `radius` steps of pose on every axis (clipped to the grid)."""
    grid = rig.grid
    centre = [round((pose[a.name] - a.start) / a.step) for a in grid.axes]
    ranges = [range(max(0, c - radius), min(a.count, c + radius + 1)) for c, a in zip(centre, grid.axes, strict=True)]
    return [grid.pose(idx) for idx in np.stack(np.meshgrid(*ranges, indexing="ij"), -1).reshape(-1, len(ranges))]


def test_persons_are_distinct_deterministic_json():
    assert N_PERSONS >= 20
    specs = [person_spec(i) for i in range(N_PERSONS)]
    assert specs == [person_spec(i) for i in range(N_PERSONS)]
    json.dumps(specs)
    assert len({s["face"] for s in specs}) == N_PERSONS
    heights = [s["height"] for s in specs]
    assert min(heights) <= 1.6 and max(heights) >= 1.85
    with pytest.raises(ValueError):
        person_spec(N_PERSONS)


@pytest.mark.parametrize("name,shape", [("arm", (240, 320, 3)), ("ptz", (480, 780, 3))])
def test_frame_shape_dtype_and_determinism(name, shape, request):
    rig = request.getfixturevalue(name)
    assert (rig.height, rig.width) == shape[:2]
    pose = rig.grid.pose(tuple(n // 3 for n in rig.grid.shape))
    a, b = rig.render(pose), rig.render(pose)
    assert a.rgb.shape == shape and a.rgb.dtype == np.uint8
    assert np.array_equal(a.rgb, b.rgb) and a.parts == b.parts
    assert a.rgb.std() > 5  # not a blank frame
    info = rig.camera_info()
    json.dumps(info)
    assert info["width"] == shape[1] and info["height"] == shape[0] and 30 <= info["fov_v_deg"] <= 45


def test_custom_size_and_bad_input():
    with make_rig("ptz", 0, width=390, height=240) as rig:
        assert rig.render(rig.face_pose()).rgb.shape == (240, 390, 3)
        with pytest.raises(ValueError):
            rig.render({"pan": 0.0})  # missing key
        with pytest.raises(ValueError):
            rig.render({"pan": 0.0, "tilt": 2.0})  # outside the tilt range
        with pytest.raises(ValueError):
            rig.render({"pan": float("nan"), "tilt": 0.0})
    for bad in [dict(rig="dome", person=0), dict(rig="arm", person=0, variant=2), dict(rig="ptz", person=-1),
                dict(rig="arm", person=0, width=0)]:
        with pytest.raises(ValueError):
            make_rig(**bad)


def test_variants_differ(ptz):
    with make_rig("ptz", 3, variant=1) as other:
        pose = ptz.face_pose()
        a, b = ptz.render(pose).rgb.astype(int), other.render(pose).rgb.astype(int)
        assert np.abs(a - b).mean() > 5
        assert ptz.camera_info()["placement"] != other.camera_info()["placement"]


@pytest.mark.parametrize("rig_name,person", [("arm", 0), ("arm", 17), ("ptz", 10), ("ptz", 21)])
def test_detector_fires_around_the_face_pose(rig_name, person, detector):
    # Persons 0 (astronaut, 1.55 m), 17 (1.90 m, farthest from the arm), 10 and 21: both size extremes.
    with make_rig(rig_name, person) as rig:
        centre = rig.face_pose()
        poses = neighbours(rig, centre) if rig_name == "ptz" else [
            q for q in neighbours(rig, centre) if q["z"] == centre["z"]]
        hits = [detector.detect(rig.render(q).rgb) for q in poses]
        assert sum(h is not None for h in hits) >= len(poses) - 1, hits
        assert is_success(detector.detect(rig.render(centre).rgb).ratio)
        # Looking down at the feet: person in view, face not, no detection.
        feet = {"y": centre["y"], "z": 0.1, "theta": -math.pi / 16} if rig_name == "arm" else {
            "pan": centre["pan"], "tilt": -math.pi / 6}
        frame = rig.render(feet)
        assert frame.parts & FEET and not frame.parts & FACE
        assert detector.detect(frame.rgb) is None


def test_parts_low_pose_and_face_pose(arm):
    low = arm.render({"y": arm.face_pose()["y"], "z": 0.1, "theta": 0.0})
    assert low.parts & FEET and low.parts & LEGS and not low.parts & FACE
    assert arm.render(arm.face_pose()).parts & FACE
    assert arm.render({"y": 0.0, "z": 0.2, "theta": math.pi / 2}).parts == 0  # the ceiling


def test_ik_residual_small_including_corners(arm):
    poses = [{"y": y, "z": z, "theta": t} for y in (-0.5, 0.5) for z in (0.1, 0.3) for t in (-math.pi / 2, math.pi / 2)]
    poses += [{"y": 0.0, "z": 0.3, "theta": -0.7363107781851077}, {"y": 0.25, "z": 0.2, "theta": 0.0}]
    for pose in poses:
        pos, rot = arm.pose_error(pose)
        assert pos < 1e-3 and rot < math.radians(0.5), (pose, pos, rot)
        eye, forward, _ = arm.view(pose)  # forward kinematics agrees with the target pose
        assert np.allclose(eye, [0.0, pose["y"], pose["z"]], atol=1e-3)
        assert np.allclose(forward, [math.cos(pose["theta"]), 0, math.sin(pose["theta"])], atol=1e-2)


def test_room_backdrop_matches_pybullet_floor(arm):
    """The painted room and pybullet agree on the camera model: the floor pybullet draws covers the pixels
    the backdrop labels as floor."""
    scene = arm.scene
    pose = {"y": 0.1, "z": 0.2, "theta": -0.2}
    eye, forward, up = arm.view(pose)
    scene.backdrop.render(eye, forward, up)
    expected = scene.backdrop.labels == FLOOR
    c = scene.room
    client = p.connect(p.DIRECT)
    try:
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=[(c.x_back - c.x_front) / 2, c.half_width, 0.001],
                                 physicsClientId=client)
        body = p.createMultiBody(0, -1, vs, [(c.x_back + c.x_front) / 2, 0, -0.001], physicsClientId=client)
        cam = scene.camera
        view = p.computeViewMatrix(list(eye), list(eye + forward), list(up), physicsClientId=client)
        proj = p.computeProjectionMatrixFOV(cam.fov_v_deg, cam.width / cam.height, cam.near, cam.far,
                                            physicsClientId=client)
        seg = np.asarray(p.getCameraImage(cam.width, cam.height, view, proj, renderer=p.ER_TINY_RENDERER,
                                          physicsClientId=client)[4]).reshape(cam.height, cam.width)
    finally:
        p.disconnect(client)
    drawn = seg == body
    assert 0.2 < expected.mean() < 0.9
    assert (drawn != expected).mean() < 0.005  # at most the edge pixels


def _render_digest(args):
    rig_name, person = args
    with make_rig(rig_name, person, width=160, height=120) as rig:
        return int(rig.render(rig.face_pose()).rgb.astype(np.int64).sum())


def test_rigs_coexist_and_work_in_spawned_workers():
    with make_rig("ptz", 5, width=160, height=120) as a:
        first = int(a.render(a.face_pose()).rgb.astype(np.int64).sum())
        with make_rig("ptz", 6, width=160, height=120) as b:
            b.render(b.face_pose())
            assert int(a.render(a.face_pose()).rgb.astype(np.int64).sum()) == first  # clients are separate
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.map(_render_digest, [("ptz", 5)], chunksize=1) == [first]
