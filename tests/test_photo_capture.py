"""Photo captures (envs.photo): the projection and its sign conventions against the sim PtzRig's own view(),
plain-photo views against crops, the HOG person box, and bad input (exit 2, one line, no file left)."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from facefind_common.core.grid import Axis, PoseGrid, ptz_grid
from facefind_common.envs import dataset, photo
from facefind_common.envs.env import make_replay_env
from facefind_common.sim.rigs import PtzRig, PtzRigConfig

VIEW = photo.ViewConfig()
FULL = ptz_grid()
BASKETBALL = Path("/usr/share/doc/opencv-doc/examples/data/basketball1.png")  # Debian package opencv-doc


def grid_pose(i: int, j: int) -> dict[str, float]:
    return FULL.pose((i, j))


def rig_pixel(pose: dict[str, float], direction: np.ndarray) -> tuple[float, float]:
    """Where the sim PtzRig's camera at `pose` sees `direction` (pixel edges), from PtzRig.view itself."""
    _, forward, up = PtzRig.view(SimpleNamespace(grid=FULL, config=PtzRigConfig()), pose)
    right = np.cross(forward, up)
    z = direction @ forward
    return (VIEW.width / 2 + VIEW.focal_px * (direction @ right) / z,
            VIEW.height / 2 - VIEW.focal_px * (direction @ up) / z)


def unit(pan: float, tilt: float) -> np.ndarray:
    return np.array([math.cos(tilt) * math.cos(pan), math.cos(tilt) * math.sin(pan), math.sin(tilt)])


def panorama_directions(width: int, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
    """Unit directions of a 2:1 panorama's pixel centres (the module's documented convention)."""
    height = width // 2
    v, u = np.mgrid[0:height, 0:width][:, rows, cols] + 0.5
    lon = (0.5 - u / width) * 2 * math.pi
    lat = (0.5 - v / height) * math.pi
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1)


def backdrop(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth random texture (so a view is never uniform and crops can be told apart)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(40, 215, (max(2, height // 40), max(2, width // 40), 3)).astype(np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)


def write_rgb(path: Path, rgb: np.ndarray) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def test_parts_are_the_sims():
    from facefind_common.sim import PARTS

    assert photo.PARTS == PARTS


def test_panorama_marker_lands_where_the_rig_sees_it(tmp_path):
    """A red dot at a known direction appears where PtzRig.view's camera would see it, and on the side the
    sign conventions say: the camera panned further left sees it right of centre, tilted higher sees it
    below centre."""
    width = 1440
    pano = backdrop(width, width // 2)
    target = unit(math.radians(10.0), math.radians(15.0))
    dot = np.degrees(np.arccos(np.clip(panorama_directions(width) @ target, -1, 1))) < 1.0
    pano[dot] = (255, 0, 0)
    path = write_rgb(tmp_path / "pano.png", pano)
    cam = photo.PhotoCamera(photo.PhotoSource(str(path), "equirectangular", person_boxes=((0, 300, 20, 400),)))
    assert cam.grid == FULL
    seen = {}
    for i, j in ((17, 19), (16, 18), (17, 18), (16, 19)):  # pan 10.8 / 8.4 deg, tilt 15.6 / 13.2 deg
        pose = grid_pose(i, j)
        rgb = cam.render(pose).rgb.astype(int)
        red = (rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
        ys, xs = np.nonzero(red)
        got = (xs.mean() + 0.5, ys.mean() + 0.5)
        want = rig_pixel(pose, target)
        assert abs(got[0] - want[0]) < 1.0 and abs(got[1] - want[1]) < 1.0, (pose, got, want)
        seen[(i, j)] = got
    cx, cy = VIEW.width / 2, VIEW.height / 2
    assert seen[(17, 19)][0] > cx and seen[(16, 19)][0] < cx  # pan + = left: the dot moves right
    assert seen[(17, 19)][1] > cy and seen[(17, 18)][1] < cy  # tilt + = up: the dot moves down
    # The documented pixel -> direction mapping, inverted by direction_pose.
    back = cam.direction_pose((0.5 - 10.0 / 360) * width, (0.5 - 15.0 / 180) * (width // 2))
    assert back["pan"] == pytest.approx(math.radians(10.0)) and back["tilt"] == pytest.approx(math.radians(15.0))


def test_panorama_face_is_centred_at_the_pose_the_projection_says(tmp_path):
    """A real face (the astronaut) rendered into a panorama at a known direction: the capture's best-centred
    pose is the grid pose nearest that direction, and the capture file says where it came from."""
    import skimage.data

    width = 4096
    pano = backdrop(width, width // 2, seed=1)
    face = skimage.data.astronaut()[20:210, 130:320]  # the face and hair (190 px square)
    pan_f, tilt_f = math.radians(7.0), math.radians(12.0)
    fwd, right, up = photo._axes(pan_f, tilt_f)
    focal = (face.shape[1] / 2) / math.tan(math.radians(3.5))  # the crop spans 7 deg, the sim's face size
    rows, cols = slice(800, 1000), slice(1850, 2100)  # a window around the face's direction
    d = panorama_directions(width, rows, cols)
    u = focal * (d @ right) / (d @ fwd) + face.shape[1] / 2
    v = -focal * (d @ up) / (d @ fwd) + face.shape[0] / 2
    inside = (u >= 0) & (u < face.shape[1]) & (v >= 0) & (v < face.shape[0])
    assert inside.any() and not inside[0].any() and not inside[-1].any()  # the window holds the whole face
    patch = cv2.remap(face, (u - 0.5).astype(np.float32), (v - 0.5).astype(np.float32), cv2.INTER_LINEAR)
    pano[rows, cols][inside] = patch[inside]
    path = write_rgb(tmp_path / "room.png", pano)
    i0 = round((pan_f - FULL.axes[0].start) / FULL.axes[0].step)  # 15: pan 6.0 deg
    j0 = round((tilt_f - FULL.axes[1].start) / FULL.axes[1].step)  # 17: tilt 10.8 deg
    grid = PoseGrid("ptz", (Axis("pan", FULL.axes[0].values[i0 - 3], FULL.axes[0].step, 7, "rad"),
                            Axis("tilt", FULL.axes[1].values[j0], FULL.axes[1].step, 1, "rad")))  # one row: fast
    box = (1850, 800, 2100, 1400)  # a person below the face
    spec = photo.PhotoCaptureSpec(sources=(photo.PhotoSource(str(path), "equirectangular", person_boxes=(box,)),),
                                  grid=grid)
    out = photo.photo_capture(spec, tmp_path / "room.mcap", progress=False)
    data = dataset.load(out)
    ratio = data.ratio[0].reshape(grid.shape)
    assert np.isfinite(ratio).all()
    assert np.unravel_index(np.nanargmin(ratio), grid.shape) == (3, 0)  # the grid pose nearest the face
    best_box = data.boxes[0, grid.flat((3, 0))]
    want = rig_pixel(grid.pose((3, 0)), unit(pan_f, tilt_f))
    assert abs(best_box[0] + best_box[2] / 2 - want[0]) < 8 and abs(best_box[1] + best_box[3] / 2 - want[1]) < 8
    src = data.meta["sources"][0]
    assert src["sha256"] == photo.sha256_file(path) and src["projection"] == "equirectangular"
    assert data.meta["scenes"] == [{"person": photo.photo_person_id(src["sha256"]), "variant": 0}]
    assert src["file"] == str(path) and data.meta["camera"]["width"] == VIEW.width
    env = make_replay_env(out)
    assert len(env.unwrapped.start_ids("train")) + len(env.unwrapped.start_ids("eval")) > 0


def test_plain_photo_views_are_its_crops(tmp_path):
    """A photo with the view's focal length, centred at a grid pose: that pose's view is the photo's central
    crop pixel for pixel; one pan step left, the crop shifted left by f tan(step); the cut grid keeps the
    rig's steps and only whole views."""
    wp, hp = 1200, 800
    img = backdrop(wp, hp, seed=2)
    path = write_rgb(tmp_path / "photo.png", img)
    hfov = math.degrees(2 * math.atan((wp / 2) / VIEW.focal_px))
    centre = grid_pose(13, 14)
    src = photo.PhotoSource(str(path), hfov_deg=hfov, person_boxes=((500, 200, 700, 700),),
                            centre_deg=(math.degrees(centre["pan"]), math.degrees(centre["tilt"])))
    cam = photo.PhotoCamera(src)
    assert cam.scale == (1.0, 1.0)
    x0, y0 = (wp - VIEW.width) // 2, (hp - VIEW.height) // 2
    crop = img[y0:y0 + VIEW.height, x0:x0 + VIEW.width].astype(int)
    assert np.abs(cam.render(centre).rgb.astype(int) - crop).max() <= 1
    left = cam.render(grid_pose(14, 14)).rgb
    shift = VIEW.focal_px * math.tan(FULL.axes[0].step)
    want = cv2.getRectSubPix(img, (41, 41), (wp / 2 - shift, hp / 2)).astype(int)
    got = left[VIEW.height // 2 - 20:VIEW.height // 2 + 21, VIEW.width // 2 - 20:VIEW.width // 2 + 21].astype(int)
    assert np.abs(got - want).mean() < 2.0
    # The cut grid: a sub-grid of the rig's (same steps, on its pose values), every view wholly inside.
    g = cam.grid
    assert [a.step for a in g.axes] == [a.step for a in FULL.axes] and g.size < FULL.size
    for a, full_axis in zip(g.axes, FULL.axes, strict=True):
        assert np.isclose(full_axis.values, a.start).any()
    corners = [(0, 0), (g.shape[0] - 1, 0), (0, g.shape[1] - 1), (g.shape[0] - 1, g.shape[1] - 1)]
    assert all(cam.render(g.pose(c)).inside == 1.0 for c in corners)
    assert g.action_steps().shape == (8, 2)
    # Filled instead: the whole grid, and a pose looking past the photo sees part photo, part flat fill.
    filled = photo.PhotoCamera(replace(src, outside="fill"))
    assert filled.grid == FULL
    edge = filled.render(grid_pose(0, 14))
    assert 0.0 < edge.inside < 1.0
    outside = edge.rgb[:, -20:].reshape(-1, 3)  # looking right (pan -30 deg): the view's right side is past the photo
    assert (outside == np.round(filled.fill).astype(np.uint8)).all()
    # Edge instead: past the photo's edge every pixel repeats a pixel of its border (here the right column).
    streaks = photo.PhotoCamera(replace(src, outside="edge")).render(grid_pose(0, 14))
    assert streaks.parts == edge.parts and streaks.inside == edge.inside
    border = img[:, -1].astype(int)
    past = streaks.rgb[::24, -20:].reshape(-1, 3).astype(int)
    assert np.abs(past[:, None, :] - border[None, :, :]).max(axis=2).min(axis=1).max() <= 3


def test_parts_follow_the_person_box(tmp_path):
    path = write_rgb(tmp_path / "p.png", backdrop(1200, 800, seed=3))
    hfov = math.degrees(2 * math.atan(600 / VIEW.focal_px))
    centre = grid_pose(13, 14)
    cam = photo.PhotoCamera(photo.PhotoSource(str(path), hfov_deg=hfov, person_boxes=((560, 0, 640, 800),),
                                              centre_deg=(math.degrees(centre["pan"]), math.degrees(centre["tilt"]))))
    assert set(cam.render(centre).part_names()) == {"torso", "arms", "legs"}  # the middle of the box
    assert cam.render(grid_pose(13, 18)).part_names()[0] == "head"  # looking up: the head, no face found
    assert cam.render(grid_pose(13, 14 - 8)).parts & (1 << photo.PARTS.index("feet"))


@pytest.mark.skipif(not BASKETBALL.exists(), reason="needs Debian's opencv-doc (apt-get install opencv-doc)")
def test_hog_finds_the_person_in_a_real_photo():
    """OpenCV's basketball1.png: the man on the left stands whole in view; HOG's box holds his face (the
    Haar cascade's) and runs from his head to his feet."""
    rgb = photo.load_image(BASKETBALL)
    boxes = photo.detect_people(rgb)
    fx, fy = 72 + 39 / 2, 91 + 39 / 2  # the Haar cascade's face box on this photo
    holding = [b for b in boxes if b[0] <= fx <= b[2] and b[1] <= fy <= b[3]]
    assert len(holding) == 1
    x0, y0, x1, y1 = holding[0]
    assert y1 - y0 > 300 and y1 > 420 and y0 < fy - 10  # head to feet, in a 480 px photo


# -- bad input: exit 2, one line on stderr, no file ----------------------------------------------------------
def _run_main(argv, capsys) -> tuple[int, list[str]]:
    rc = photo.main(argv)
    return rc, capsys.readouterr().err.strip().splitlines()


def _no_files(folder: Path, out: Path) -> bool:
    return not out.exists() and not list(folder.glob(out.name + "*"))


def test_not_an_image_is_exit_2_in_a_process(tmp_path):
    bad = tmp_path / "notes.jpg"
    bad.write_text("not a picture\n")
    out = tmp_path / "c.mcap"
    r = subprocess.run([sys.executable, "-m", "facefind_common.envs.photo", "--photo", str(bad), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "not an image" in r.stderr
    assert _no_files(tmp_path, out)


def _cli_has_photo() -> bool:
    from facefind_common import cli

    capture = cli.build_parser()._subparsers._group_actions[0].choices["capture"]
    return any("--photo" in a.option_strings for a in capture._actions)


@pytest.mark.skipif(not _cli_has_photo(), reason="facefind capture has no --photo yet")
def test_facefind_capture_photo_bad_input(tmp_path, capsys):
    from facefind_common import cli

    bad = tmp_path / "notes.jpg"
    bad.write_text("not a picture\n")
    out = tmp_path / "c.mcap"
    rc = cli.main(["capture", "--rig", "ptz", "--photo", str(bad), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not an image" in err[0] and _no_files(tmp_path, out)


def test_bad_inputs_are_one_line_and_leave_no_file(tmp_path, capsys):
    out = tmp_path / "c.mcap"
    wide = write_rgb(tmp_path / "wide.png", backdrop(600, 200))
    rc, err = _run_main(["--photo", str(wide), "--panorama", "--person-box", "0,0,10,10", "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "2:1" in err[0] and "600x200" in err[0]
    rc, err = _run_main(["--photo", str(wide), "--hfov", "90", "--person-box", "500,50,700,150", "--out", str(out)],
                        capsys)
    assert rc == 2 and len(err) == 1 and "person box" in err[0] and "not inside" in err[0]
    rc, err = _run_main(["--photo", str(wide), "--person-box", "1,2,3", "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "x0,y0,x1,y1" in err[0]
    # No face to estimate the field of view from (a real photo: the cameraman's face is behind his camera).
    import skimage.data

    cameraman = write_rgb(tmp_path / "camera.png", np.stack([skimage.data.camera()] * 3, axis=-1))
    rc, err = _run_main(["--photo", str(cameraman), "--person-box", "0,50,300,512", "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "no face detected" in err[0]
    assert _no_files(tmp_path, out)


def test_no_face_at_any_pose_writes_nothing(tmp_path):
    ramp = np.linspace(30, 220, 900, dtype=np.float32)  # a plain gradient: nothing face-like anywhere
    path = write_rgb(tmp_path / "empty.png", np.repeat(np.tile(ramp, (600, 1))[..., None], 3, axis=2).astype(np.uint8))
    grid = PoseGrid("ptz", (Axis("pan", FULL.axes[0].values[12], FULL.axes[0].step, 3, "rad"),
                            Axis("tilt", FULL.axes[1].values[12], FULL.axes[1].step, 1, "rad")))
    source = photo.PhotoSource(str(path), hfov_deg=90, person_boxes=((0, 0, 450, 600),))
    spec = photo.PhotoCaptureSpec(sources=(source,), grid=grid)
    out = tmp_path / "c.mcap"
    with pytest.raises(photo.PhotoError, match="no face at any of the 3 poses"):
        photo.photo_capture(spec, out, progress=False)
    assert _no_files(tmp_path, out)
