"""Lifelike persons and rooms (sim/body.py, people.py, props.py, textures.py and the randomisation parts that
use them): real proportions, poses, each option changing the render, determinism, the face detector."""

from __future__ import annotations

import json
import math
from functools import lru_cache

import numpy as np
import pybullet as p
import pytest

from facefind_common.core.mdp import FaceDetector, is_success
from facefind_common.sim import PARTS, person_spec
from facefind_common.sim.body import POSES
from facefind_common.sim.persons import FACE_SIZE
from facefind_common.sim.randomise import PEOPLE, Randomisation, SceneDraw, apply_image, scene_draw
from facefind_common.sim.rigs import LIGHTS
from facefind_common.sim.room import RoomConfig
from facefind_common.sim.scene import Camera, Placement, Scene

FACE = PARTS.index("face")
PERSON = 3


def look_draw(person: int = PERSON, seed: int = 0, **options) -> SceneDraw:
    """A draw with a lifelike body and the given options; the look drawn from (seed, person)."""
    cfg = Randomisation(body=1, **options)
    return scene_draw(cfg, np.random.default_rng([seed, person, 0]), np.random.default_rng([seed, person]))


def build(draw: SceneDraw | None, person: int = PERSON, camera: Camera | None = None, x: float = 3.0) -> Scene:
    cam = camera or Camera(240, 320, 55.0)
    light, room = (LIGHTS[0], RoomConfig()) if draw is None else (draw.light(LIGHTS[0]), draw.room(RoomConfig()))
    scene = Scene(cam, light, room, 0)
    scene.add_person(person_spec(person), Placement(x=x, y=0.0), FACE_SIZE, 96, draw)
    return scene


def look_at(scene: Scene, eye, target) -> tuple[np.ndarray, np.ndarray]:
    """Render from eye towards target with no roll; (rgb, segmentation)."""
    eye = np.asarray(eye, float)
    fw = np.asarray(target, float) - eye
    fw /= np.linalg.norm(fw)
    right = np.cross(fw, [0, 0, 1.0])
    up = np.cross(right / np.linalg.norm(right), fw)
    frame = scene.render(eye, fw, up)
    return frame.rgb, scene.last_segmentation


def whole_body(draw: SceneDraw | None, person: int = PERSON) -> tuple[np.ndarray, np.ndarray, Scene]:
    scene = build(draw, person)
    rgb, seg = look_at(scene, (0.0, 0.0, 1.0), (3.0, 0.0, 0.95))
    return rgb, seg, scene


def part_pixels(scene: Scene, seg: np.ndarray, part: int) -> np.ndarray:
    bodies = [b for b, k in scene._part_of_body.items() if k == part]
    return np.isin(seg, bodies)


def extent(mask: np.ndarray) -> tuple[int, int]:
    """(height, width) in pixels of a mask's bounding box."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(rows[-1] - rows[0] + 1), int(cols[-1] - cols[0] + 1)


@pytest.fixture(scope="module")
def detector():
    return FaceDetector()


def test_real_proportions_in_a_render():
    """The face (the head's front, chin to hairline) about 0.18 m tall and 0.16 m wide: a tenth of the body's
    height, as on an adult (the head, chin to crown, 0.23 m); the box figure's 0.30 m face made it a sixth."""
    for draw, lo, hi in ((look_draw(), 0.085, 0.125), (None, 0.14, 0.2)):
        _, seg, scene = whole_body(draw)
        person = seg >= 0
        body_h, _ = extent(person)
        face_h, face_w = extent(part_pixels(scene, seg, FACE))
        assert lo < face_h / body_h < hi, (draw is None, face_h, body_h)
        if draw is not None:
            assert 1.0 < face_h / face_w < 1.4, (face_h, face_w)
            # Stature as specified: the body spans height H at 3 m (focal from the camera's field of view).
            f = scene.camera.focal_px
            assert abs(body_h - f * person_spec(PERSON)["height"] / 3.0) < 0.12 * body_h
        scene.close()


def test_poses_make_different_silhouettes():
    masks = {}
    for pose in POSES:
        draw = look_draw()
        draw = SceneDraw(**{**draw.__dict__, "look": {**draw.look, "pose": pose,
                                                       "turn": 0.6 if pose == "turned" else 0.0}})
        _, seg, scene = whole_body(draw)
        masks[pose] = seg >= 0
        scene.close()
    for i, a in enumerate(POSES):
        for b in POSES[i + 1:]:
            iou = (masks[a] & masks[b]).sum() / (masks[a] | masks[b]).sum()
            assert iou < 0.93, (a, b, iou)


# Each option against the same draw without it (a lifelike body in both).
OPTIONS = {
    "skin": {"skin": 1}, "hair": {"hair": 1}, "clothing": {"clothing": 1}, "poses": {"poses": 1},
    "cutout": {"cutout": 1}, "room_photos": {"room_photos": 1}, "props": {"props": 4},
    "occlusion": {"occlusion": 1}, "distractors": {"distractors": 3}, "light_colour": {"light_colour": 0.3},
}
WIDE = Camera(320, 240, 60.0)  # wide enough to show the props and people around the person


@lru_cache(maxsize=4)
def wide_base(seed: int) -> np.ndarray:
    scene = build(look_draw(seed=seed), camera=WIDE)
    rgb, _ = look_at(scene, (0.0, 0.0, 1.2), (3.0, 0.0, 1.0))
    scene.close()
    return rgb


@pytest.mark.parametrize("name", sorted(OPTIONS))
def test_each_option_changes_the_render(name):
    changed = []
    for seed in range(3):  # a draw may place nothing in view (zero props, say); one of three must show
        scene = build(look_draw(seed=seed, **OPTIONS[name]), camera=WIDE)
        rgb, _ = look_at(scene, (0.0, 0.0, 1.2), (3.0, 0.0, 1.0))
        scene.close()
        # Renders are exact (no noise), so every changed pixel is the option's: count clearly changed ones.
        changed.append(int((np.abs(rgb.astype(int) - wide_base(seed).astype(int)).max(-1) > 8).sum()))
        if changed[-1] >= 40:
            break
    assert max(changed) >= 40, (name, changed)


def test_body_option_replaces_the_box_figure():
    a, _, s1 = whole_body(None)
    b, _, s2 = whole_body(look_draw())
    s1.close()
    s2.close()
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 2


def test_image_options_change_the_frame():
    rgb, _, scene = whole_body(look_draw())
    scene.close()
    for opts in ({"auto_exposure": 1.0}, {"noise_std": 4.0}, {"blur_sigma": 2.0}, {"jpeg_quality": (20, 20)}):
        draw = look_draw(**opts)
        out = apply_image(rgb, draw, np.random.default_rng(0))
        assert out.shape == rgb.shape and out.dtype == np.uint8
        assert (np.abs(out.astype(int) - rgb.astype(int)).max(-1) > 3).sum() > 500, opts


def test_auto_exposure_brightens_a_dark_frame():
    dark = np.full((60, 80, 3), 30, np.uint8)
    draw = SceneDraw(auto_exposure=1.0)
    assert apply_image(dark, draw, np.random.default_rng(0)).mean() > 60


def test_deterministic_by_seed():
    d1 = scene_draw(PEOPLE, np.random.default_rng([5, PERSON, 1]), np.random.default_rng([5, PERSON]))
    d2 = scene_draw(PEOPLE, np.random.default_rng([5, PERSON, 1]), np.random.default_rng([5, PERSON]))
    d3 = scene_draw(PEOPLE, np.random.default_rng([6, PERSON, 1]), np.random.default_rng([6, PERSON]))
    assert d1 == d2 and d1 != d3
    json.dumps(d1.to_dict())
    # The person's look comes from the person's rng alone: the same in both variants.
    other = scene_draw(PEOPLE, np.random.default_rng([5, PERSON, 0]), np.random.default_rng([5, PERSON]))
    assert (other.look, other.cutout) == (d1.look, d1.cutout)
    d = look_draw(seed=1, hair=1, clothing=1, room_photos=1, props=3, distractors=2)
    a, _, s1 = whole_body(d)
    b, _, s2 = whole_body(d)
    s1.close()
    s2.close()
    assert np.array_equal(a, b)


def test_people_preset_parses_with_overrides():
    assert Randomisation.parse("people") == PEOPLE
    cfg = Randomisation.parse("people,clothing=0,props=1")
    assert cfg.clothing == 0 and cfg.props == 1 and cfg.body == 1
    with pytest.raises(ValueError, match="cutout"):
        Randomisation(cutout=1.5)


def test_detector_finds_frontal_faces(detector):
    """PTZ intrinsics (780x480, 32 deg), the camera at 1.1 m aimed at the face, persons 2.6-3.4 m away."""
    cam = Camera(780, 480, 32.0)
    found = centred = 0
    persons = range(8)
    for person in persons:
        draw = look_draw(person, skin=1, hair=1, clothing=1)
        x = 2.6 + 0.8 * person_spec(person)["distance_u"]
        scene = build(draw, person, cam, x=x)
        rgb, _ = look_at(scene, (0, 0, 1.1), scene.face_centre)
        scene.close()
        hit = detector.detect(rgb)
        found += hit is not None
        centred += hit is not None and is_success(hit.ratio)
    assert found >= 7 and centred >= 7, (found, centred)


def test_cutout_keys_out_its_background(detector):
    draw = look_draw(cutout=1)
    assert draw.cutout is not None and draw.look is None
    cam = Camera(780, 480, 32.0)
    scene = build(draw, PERSON, cam)
    rgb, seg = look_at(scene, (0, 0, 1.1), scene.face_centre)
    scene.close()
    # No key colour left on the cut-out: every keyed pixel became room.
    from facefind_common.sim.people import is_key

    on_cutout = np.isin(seg, list(scene.keyed_bodies))
    assert on_cutout.sum() > 10_000 and not is_key(rgb)[on_cutout].any()
    hit = detector.detect(rgb)
    assert hit is not None and is_success(hit.ratio)
    assert seg[int(rgb.shape[0] * 0.5), int(rgb.shape[1] * 0.5)] >= 0  # the face is the cut-out's


def test_distractors_face_away_and_add_no_parts():
    draw = look_draw(seed=2, distractors=3)
    assert draw.distractors, "seed 2 draws at least one distractor"
    for d in draw.distractors:
        assert math.radians(110) <= d["yaw"] <= math.radians(250)
    with_them, without = build(draw), build(look_draw(seed=2))
    # Their bodies are in the world but not in the parts mask: the same parts, more bodies.
    assert sorted(with_them._part_of_body.values()) == sorted(without._part_of_body.values())
    assert p.getNumBodies(physicsClientId=with_them.client) > p.getNumBodies(physicsClientId=without.client)
    with_them.close()
    without.close()
