"""Captures from real images: the PTZ rig's pose grid over a 360 degree panorama or a plain photograph.

A PTZ camera turns about its optical centre, so everything it can see from one place is one image on the
sphere of directions. A panorama holds the whole sphere; a photograph a piece of it. For every pose of the
`PtzRig` grid this module renders the pinhole view a camera with the rig's intrinsics (780x480, 32 deg
vertical field of view) would see from the image's centre of projection, runs the project's Haar detector
on it for the face and the reward, and writes a normal capture file (envs.dataset): the replay env, the
trainer, the evaluator and the report read it like any other. The paper collected its PTZ data with a real
camera; a phone panorama of a room gives the same dataset without one.

Conventions are `PtzRig`'s: pose (pan, tilt) in radians looks along (cos tilt cos pan, cos tilt sin pan,
sin tilt) in a frame with x ahead, y left and z up; pan + turns left, tilt + turns up; the image's up is
the world's up turned by the tilt (no roll).

- **Equirectangular panorama** (width = 2 x height): column u, row v (pixel edges, 0..W and 0..H) hold the
  direction at longitude lon = (0.5 - u / W) * 360 deg (+ = left; the centre column is pan 0) and latitude
  lat = (0.5 - v / H) * 180 deg (+ = up). Each view is the exact pinhole reprojection (cv2.remap, bilinear),
  wrapping across the seam and through the poles.
- **Plain photograph**: a pinhole image with its principal point at the centre, square pixels and no
  distortion, horizontal field of view `hfov_deg` (given, or estimated: the largest face the detector finds
  inside a person box is taken to be `face_width_m` wide at `face_distance_m`, about where the sim rig's
  persons stand), its centre seen at pose `centre_deg` (default straight ahead, level). Views are the exact
  homography between the two pinhole cameras that share the centre. A view that would leave the photo is
  handled by `outside`:
  - ``"cut"`` (default): the grid is cut to the largest rectangle of poses whose views lie wholly inside the
    photo. The capture's grid keeps the rig's steps and pose values, so every action still lands on a grid
    pose, and an action off the cut grid is out of range (-1, the episode ends), like the rig's own limits.
    A photo narrower than a view in either direction has no such pose and is refused, and a face too near
    the photo's edge for a whole view to centre it leaves no success pose (refused too).
  - ``"fill"``: the rig's whole grid; what lies outside the photo is painted in the photo's mean colour (a
    blank wall), and parts count only the person inside the photo.
  - ``"edge"``: the rig's whole grid; outside the photo each ray takes the nearest pixel of the photo's edge
    (streaks; rays more than 90 deg from the photo's axis get the mean colour). Parts as with "fill".
- **Persons** (`parts`, the dataset's visible-parts bitmask over PARTS): boxes in source-image pixels, given
  or from OpenCV's HOG people detector (its boxes shrunk to the person inside the 64x128 window). A box is
  taken as a whole standing person, in adult proportions: head 0-13 % of its height, torso 13-52 % (the
  middle 60 % of its width; the outer 20 % each side are arms), legs 52-94 %, feet 94-100 %; the faces the
  detector finds in the source image inside a box are its face. A box that holds only part of a person
  (a portrait) mislabels which parts are seen, not whether the person is. A part counts as visible when
  it covers at least 0.1 % of the frame, the sim's threshold.
- **Scenes**: one per source, variant 0, person id `photo_person_id(sha256)`: stable per file and apart from
  the sim's persons, so photo and sim captures merge (envs.dataset.load_all).
- **Resolution**: a source sharper than the view (more pixels per radian than the view's focal length) is
  first reduced with area averaging to the view's scale, so the bilinear remap does not alias.

Bad input (not an image, a panorama that is not 2:1, a person box outside the image, no person found, no
pose with a detected face, a photo too narrow for any whole view) raises `PhotoError` with one line, which
the command line prints on stderr with exit status 2; the capture is written to a temporary file and
renamed only when complete, so a failed capture leaves no file.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import multiprocessing as mp
import os
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from facefind_common import __version__
from facefind_common.core import oracle
from facefind_common.core.grid import Axis, PoseGrid, ptz_grid
from facefind_common.core.mdp import TAU, DetectorConfig, FaceDetector, to_state
from facefind_common.envs import dataset

PARTS: tuple[str, ...] = ("face", "head", "torso", "arms", "legs", "feet")  # as sim.PARTS (a test checks)
MIN_PART_FRACTION = 1e-3  # as the sim: a part counts when it covers 0.1 % of the frame
PHOTO_VERSION = 1  # bump when a change here changes what a capture holds
PROJECTIONS = ("equirectangular", "pinhole")
OUTSIDE = ("cut", "fill", "edge")
PHOTO_PERSON_BASE = 100_000

# Person box bands (fractions of the box height) in adult proportions; arms are the outer 20 % of the
# torso band on each side.
_BANDS = (("head", 0.0, 0.13), ("torso", 0.13, 0.52), ("legs", 0.52, 0.94), ("feet", 0.94, 1.0))
_ARM_FRACTION = 0.2
# HOG's 64x128 window holds a person about 48x112 px: shrink its boxes to that.
_HOG_SHRINK = (0.125, 0.0625)


class PhotoError(ValueError):
    """Input that cannot make a photo capture; the message is one line for the user."""


@dataclass(frozen=True)
class ViewConfig:
    """The virtual PTZ camera: the sim PtzRig's intrinsics (rigs.PtzRigConfig)."""

    width: int = 780
    height: int = 480
    fov_v_deg: float = 32.0

    @property
    def focal_px(self) -> float:
        return (self.height / 2) / math.tan(math.radians(self.fov_v_deg) / 2)

    @property
    def fov_h_deg(self) -> float:
        return math.degrees(2 * math.atan((self.width / 2) / self.focal_px))


@dataclass(frozen=True)
class PhotoSource:
    """One real image and how to read it."""

    path: str
    projection: str = "pinhole"  # "equirectangular" (a 360 x 180 deg panorama) or "pinhole" (a photo)
    hfov_deg: float | None = None  # pinhole: horizontal field of view; None = estimated from the face
    person_boxes: tuple[tuple[int, int, int, int], ...] | None = None  # x0, y0, x1, y1; None = HOG
    centre_deg: tuple[float, float] = (0.0, 0.0)  # pinhole: (pan, tilt) at which the photo's centre is seen
    outside: str = "cut"  # pinhole: "cut" the grid to the photo, or "fill" / "edge" the rest of the sphere
    face_width_m: float = 0.16  # the Haar box of a real face, about its width
    face_distance_m: float = 3.0  # the middle of the sim PtzRig's 2.6-3.4 m

    def __post_init__(self):
        if self.projection not in PROJECTIONS:
            raise PhotoError(f"projection must be one of {PROJECTIONS}, got {self.projection!r}")
        if self.outside not in OUTSIDE:
            raise PhotoError(f"outside must be one of {OUTSIDE}, got {self.outside!r}")
        if self.hfov_deg is not None and not 1.0 <= float(self.hfov_deg) < 180.0:
            raise PhotoError(f"--hfov must be in [1, 180) degrees, got {self.hfov_deg!r}")


@dataclass(frozen=True)
class PhotoFrame:
    """What the virtual camera sees at a pose (the sim's RenderedFrame, plus how much of it is image)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    parts: int  # bitmask over PARTS
    inside: float  # fraction of the frame's pixels that come from the source image

    def part_names(self) -> list[str]:
        return [name for i, name in enumerate(PARTS) if self.parts >> i & 1]


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_image(path: str | os.PathLike) -> np.ndarray:
    """RGB uint8 (H, W, 3); PhotoError when the file is missing or not an image OpenCV reads."""
    p = Path(path)
    if not p.is_file():
        raise PhotoError(f"{p}: no such file")
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise PhotoError(f"{p}: not an image (OpenCV cannot decode it)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def detect_people(rgb: np.ndarray, max_side: int = 1280) -> list[tuple[int, int, int, int]]:
    """OpenCV's HOG people detector (Dalal-Triggs, default SVM): person boxes (x0, y0, x1, y1) in rgb's
    pixels, after non-maximum suppression, shrunk to the person inside the detection window."""
    h, w = rgb.shape[:2]
    scale = min(1.0, max_side / max(h, w))
    if min(h, w) * scale < 160:  # the window is 64x128: let a small photo's persons be found
        scale = 160 / min(h, w)
    img = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    rects, weights = hog.detectMultiScale(img, winStride=(8, 8), padding=(16, 16), scale=1.05)
    if len(rects) == 0:
        return []
    scores = np.asarray(weights, np.float32).reshape(-1)
    keep = cv2.dnn.NMSBoxes([list(map(int, r)) for r in rects], scores.tolist(), 0.3, 0.4)
    out = []
    for i in np.asarray(keep).reshape(-1):
        x, y, bw, bh = (float(v) for v in rects[int(i)])
        sx, sy = _HOG_SHRINK[0] * bw, _HOG_SHRINK[1] * bh
        box = (x + sx, y + sy, x + bw - sx, y + bh - sy)
        x0, y0, x1, y1 = (int(round(v / scale)) for v in box)
        out.append((max(0, x0), max(0, y0), min(w, x1), min(h, y1)))
    return out


def parse_box(text: str) -> tuple[int, int, int, int]:
    """'x0,y0,x1,y1' (pixels of the source image) -> a tuple; PhotoError when malformed."""
    try:
        x0, y0, x1, y1 = (int(round(float(v))) for v in text.split(","))
    except ValueError:
        raise PhotoError(f"--person-box must be x0,y0,x1,y1 in pixels, got {text!r}") from None
    return x0, y0, x1, y1


def _check_box(box, width: int, height: int, name: str) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (int(v) for v in box)
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise PhotoError(f"{name}: person box {x0},{y0},{x1},{y1} is not inside the {width}x{height} image "
                         "(need 0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height)")
    return x0, y0, x1, y1


def _axes(pan: float, tilt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forward, right, up) of the camera at (pan, tilt), PtzRig.view's frame (x ahead, y left, z up)."""
    cp, sp, ct, st = math.cos(pan), math.sin(pan), math.cos(tilt), math.sin(tilt)
    forward = np.array([ct * cp, ct * sp, st])
    up = np.array([-st * cp, -st * sp, ct])
    return forward, np.cross(forward, up), up


def _view_rays(view: ViewConfig, pan: float, tilt: float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """World directions (len(ys), len(xs), 3), unnormalised, through the view's pixel coordinates xs, ys
    (pixel edges: the centre of pixel j is j + 0.5)."""
    forward, right, up = _axes(pan, tilt)
    x = (xs - view.width / 2)[None, :, None]
    y = (ys - view.height / 2)[:, None, None]
    return view.focal_px * forward + x * right - y * up


class PhotoCamera:
    """A virtual PTZ camera at a real image's centre of projection: pose -> PhotoFrame.

    `grid` is the pose grid it moves on: the PtzRig grid, or for a plain photo with outside="cut" the part
    of it whose views lie wholly in the photo (a grid given explicitly is used as it is)."""

    def __init__(self, source: PhotoSource, view: ViewConfig = ViewConfig(),
                 detector: DetectorConfig | None = None, grid: PoseGrid | None = None):
        self.source = source
        self.view = view
        self.name = Path(source.path).name
        rgb = load_image(source.path)
        self.sha256 = sha256_file(source.path)
        h, w = rgb.shape[:2]
        self.source_size = (w, h)
        self._detector = FaceDetector(detector)
        if source.projection == "equirectangular" and w != 2 * h:
            raise PhotoError(f"{self.name}: a 360 degree equirectangular panorama is 2:1 (width = 2 x height), "
                             f"this image is {w}x{h}")
        boxes = source.person_boxes
        if boxes is None:
            boxes = detect_people(rgb)
            self.person_from = "hog"
            if not boxes:
                raise PhotoError(f"{self.name}: OpenCV's HOG people detector finds no person; give "
                                 "--person-box x0,y0,x1,y1")
        else:
            self.person_from = "given"
            boxes = [_check_box(b, w, h, self.name) for b in boxes]
        self.person_boxes = [tuple(int(v) for v in b) for b in boxes]
        self.source_faces = self._faces_in(rgb, self.person_boxes)
        if source.projection == "equirectangular":
            self.hfov_deg = 360.0
            px_per_rad = w / (2 * math.pi)
        else:
            self.hfov_deg = float(source.hfov_deg) if source.hfov_deg is not None else self._estimate_hfov()
            px_per_rad = (w / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        # Reduce a source sharper than the view to the view's scale (area averaging; no aliasing in remap).
        scale = min(1.0, view.focal_px / px_per_rad)
        if scale < 0.999:
            rgb = cv2.resize(rgb, (max(2, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        self.scale = (rgb.shape[1] / w, rgb.shape[0] / h)
        self.rgb = rgb
        self.labels = self._label_image()
        if source.projection == "equirectangular":
            self.focal_src = None
            self._rgb_pad, self._lab_pad = self._pad_panorama(rgb), self._pad_panorama(self.labels)
        else:
            self.focal_src = (rgb.shape[1] / 2) / math.tan(math.radians(self.hfov_deg) / 2)
            self.fill = tuple(float(v) for v in rgb.reshape(-1, 3).mean(axis=0))
        self._xs = np.arange(view.width) + 0.5
        self._ys = np.arange(view.height) + 0.5
        self.grid = grid if grid is not None else self._default_grid()

    # -- set-up ---------------------------------------------------------------------------------------------
    def _estimate_hfov(self) -> float:
        """The field of view at which the largest face inside a person box is face_width_m wide at
        face_distance_m (faces elsewhere are more often the cascade's false detections)."""
        if not self.source_faces:
            raise PhotoError(f"{self.name}: no face detected inside the person box(es) to estimate the photo's "
                             "field of view from; give --hfov DEG")
        face_px = max(x1 - x0 for x0, _, x1, _ in self.source_faces)
        focal = face_px * self.source.face_distance_m / self.source.face_width_m
        return math.degrees(2 * math.atan((self.source_size[0] / 2) / focal))

    def _faces_in(self, rgb, boxes) -> list[tuple[int, int, int, int]]:
        """Faces (x0, y0, x1, y1) the detector finds in the source image whose centre lies in a person box."""
        c = self._detector.config
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if max(gray.shape) > 4000:  # a large panorama: faces are large too; keep the cascade fast
            f = 4000 / max(gray.shape)
            gray = cv2.resize(gray, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        else:
            f = 1.0
        found = self._detector._cascade.detectMultiScale(
            gray, scaleFactor=c.scale_factor, minNeighbors=c.min_neighbors, minSize=tuple(c.min_size))
        out = []
        for x, y, bw, bh in (np.asarray(found).reshape(-1, 4) / f):
            cx, cy = x + bw / 2, y + bh / 2
            if any(b[0] <= cx <= b[2] and b[1] <= cy <= b[3] for b in boxes):
                out.append(tuple(int(round(v)) for v in (x, y, x + bw, y + bh)))
        return out

    def _label_image(self) -> np.ndarray:
        """uint8 image at self.rgb's size: 0 = no person, i + 1 = PARTS[i]."""
        h, w = self.rgb.shape[:2]
        sx, sy = self.scale
        lab = np.zeros((h, w), np.uint8)
        idx = {name: i + 1 for i, name in enumerate(PARTS)}

        def fill(x0, y0, x1, y1, value):
            lab[int(round(y0 * sy)):int(round(y1 * sy)), int(round(x0 * sx)):int(round(x1 * sx))] = value

        for x0, y0, x1, y1 in self.person_boxes:
            bh, bw = y1 - y0, x1 - x0
            for name, a, b in _BANDS:
                fill(x0, y0 + a * bh, x1, y0 + b * bh, idx[name])
                if name == "torso":
                    arm = _ARM_FRACTION * bw
                    fill(x0, y0 + a * bh, x0 + arm, y0 + b * bh, idx["arms"])
                    fill(x1 - arm, y0 + a * bh, x1, y0 + b * bh, idx["arms"])
        for x0, y0, x1, y1 in self.source_faces:
            fill(x0, y0, x1, y1, idx["face"])
        return lab

    @staticmethod
    def _pad_panorama(img: np.ndarray) -> np.ndarray:
        """Two wrapped columns on the right, two replicated rows above and below: the seam interpolates
        across, and rays at the poles stay inside."""
        img = np.concatenate([img, img[:, :2]], axis=1)
        return cv2.copyMakeBorder(img, 2, 2, 0, 0, cv2.BORDER_REPLICATE)

    def _default_grid(self) -> PoseGrid:
        full = ptz_grid()
        if self.source.projection == "equirectangular" or self.source.outside != "cut":
            return full
        return self._cut_grid(full)

    def _cut_grid(self, full: PoseGrid) -> PoseGrid:
        """The largest rectangle of `full`'s poses whose views lie wholly inside the photo."""
        pan_ax, tilt_ax = full.axes
        ok = np.zeros(full.shape, bool)
        w, h = self.view.width, self.view.height
        # The view's border: a pinhole view's edges map to the photo's straight lines, so the border decides.
        bx = np.concatenate([np.linspace(0, w, 32), np.full(32, w), np.linspace(w, 0, 32), np.zeros(32)])
        by = np.concatenate([np.zeros(32), np.linspace(0, h, 32), np.full(32, h), np.linspace(h, 0, 32)])
        for i, pan in enumerate(pan_ax.values):
            for j, tilt in enumerate(tilt_ax.values):
                forward, right, up = _axes(pan, tilt)
                rays = (self.view.focal_px * forward + (bx - w / 2)[:, None] * right - (by - h / 2)[:, None] * up)
                u, v, front = self._pinhole_coords(rays)
                hp, wp = self.rgb.shape[:2]
                ok[i, j] = bool(np.all(front & (u >= 0) & (u <= wp) & (v >= 0) & (v <= hp)))
        best, area = None, 0
        csum = np.zeros((ok.shape[0] + 1, ok.shape[1] + 1), np.int64)
        csum[1:, 1:] = ok.cumsum(0).cumsum(1)
        n0, n1 = ok.shape
        for a0 in range(n0):
            for a1 in range(a0, n0):
                for b0 in range(n1):
                    for b1 in range(b0, n1):
                        size = (a1 - a0 + 1) * (b1 - b0 + 1)
                        if size <= area:
                            continue
                        inside = csum[a1 + 1, b1 + 1] - csum[a0, b1 + 1] - csum[a1 + 1, b0] + csum[a0, b0]
                        if inside != size:
                            break  # a wider rectangle from b0 holds this one's outside pose too
                        best, area = (a0, a1, b0, b1), size
        if best is None:
            wp, hp = self.source_size
            vfov = math.degrees(2 * math.atan((hp / 2) / ((wp / 2) / math.tan(math.radians(self.hfov_deg) / 2))))
            raise PhotoError(f"{self.name}: no pose of the PTZ grid sees a view wholly inside the photo (it spans "
                             f"{self.hfov_deg:.1f} x {vfov:.1f} deg, a view {self.view.fov_h_deg:.1f} x "
                             f"{self.view.fov_v_deg:.1f} deg); give a larger --hfov or --outside fill")
        a0, a1, b0, b1 = best
        return PoseGrid("ptz", (
            Axis(pan_ax.name, float(pan_ax.values[a0]), pan_ax.step, a1 - a0 + 1, pan_ax.unit),
            Axis(tilt_ax.name, float(tilt_ax.values[b0]), tilt_ax.step, b1 - b0 + 1, tilt_ax.unit),
        ))

    # -- projection -----------------------------------------------------------------------------------------
    def _pinhole_coords(self, rays: np.ndarray):
        """Photo pixel coordinates (pixel edges) of world rays, and whether each ray is in front of it."""
        pan, tilt = (math.radians(v) for v in self.source.centre_deg)
        forward, right, up = _axes(pan, tilt)
        z = rays @ forward
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        hp, wp = self.rgb.shape[:2]
        u = self.focal_src * (rays @ right) / zs + wp / 2
        v = -self.focal_src * (rays @ up) / zs + hp / 2
        return u, v, front

    def source_coords(self, pose: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per view pixel: (u, v) in the (reduced) source image, pixel edges; whether it is in the image; and
        whether its ray is in front of the image plane (always, for a panorama)."""
        rays = _view_rays(self.view, float(pose["pan"]), float(pose["tilt"]), self._xs, self._ys)
        if self.focal_src is None:
            hp, wp = self.rgb.shape[:2]
            lon = np.arctan2(rays[..., 1], rays[..., 0])
            lat = np.arctan2(rays[..., 2], np.hypot(rays[..., 0], rays[..., 1]))
            u = (0.5 - lon / (2 * math.pi)) * wp
            v = (0.5 - lat / math.pi) * hp
            every = np.ones(u.shape, bool)
            return u, v, every, every
        u, v, front = self._pinhole_coords(rays)
        hp, wp = self.rgb.shape[:2]
        return u, v, front & (u >= 0) & (u <= wp) & (v >= 0) & (v <= hp), front

    def render(self, pose: dict[str, float]) -> PhotoFrame:
        u, v, inside, front = self.source_coords(pose)
        if self.focal_src is None:
            wp = self.rgb.shape[1]
            mx = (np.mod(u - 0.5, wp)).astype(np.float32)  # into the padded image: +0 columns, +2 rows
            my = (v - 0.5 + 2).astype(np.float32)
            rgb = cv2.remap(self._rgb_pad, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            lab = cv2.remap(self._lab_pad, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        else:
            mx = np.where(inside, u - 0.5, -4.0).astype(np.float32)
            my = np.where(inside, v - 0.5, -4.0).astype(np.float32)
            lab = cv2.remap(self.labels, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            if self.source.outside == "edge":
                hp, wp = self.rgb.shape[:2]
                ex = np.clip(u - 0.5, 0, wp - 1).astype(np.float32)
                ey = np.clip(v - 0.5, 0, hp - 1).astype(np.float32)
                rgb = cv2.remap(self.rgb, ex, ey, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                rgb[~front] = np.asarray(np.round(self.fill), np.uint8)
            else:
                rgb = cv2.remap(self.rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=self.fill)
                if not inside.all():  # bilinear taps at the photo's edge blend with the fill; keep the fill clean
                    rgb[~inside] = np.asarray(np.round(self.fill), np.uint8)
        counts = np.bincount(lab.ravel(), minlength=len(PARTS) + 1)[1:]
        bits = np.flatnonzero(counts >= MIN_PART_FRACTION * lab.size)
        return PhotoFrame(rgb, int(sum(1 << int(i) for i in bits)), float(inside.mean()))

    def frame(self, pose: dict[str, float]) -> np.ndarray:
        """The RGB frame at a pose (what `facefind find --photo` shows the policy's detector)."""
        return self.render(pose).rgb

    def direction_pose(self, u: float, v: float) -> dict[str, float]:
        """The (pan, tilt) that looks at source pixel (u, v) (pixel edges, original resolution)."""
        wp, hp = self.source_size
        if self.focal_src is None:
            return {"pan": (0.5 - u / wp) * 2 * math.pi, "tilt": (0.5 - v / hp) * math.pi}
        pan, tilt = (math.radians(a) for a in self.source.centre_deg)
        forward, right, up = _axes(pan, tilt)
        f = (wp / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        d = f * forward + (u - wp / 2) * right - (v - hp / 2) * up
        return {"pan": math.atan2(d[1], d[0]), "tilt": math.atan2(d[2], math.hypot(d[0], d[1]))}

    def camera_info(self) -> dict:
        v = self.view
        return {
            "source": "photo", "rig": "ptz", "width": v.width, "height": v.height, "fov_v_deg": v.fov_v_deg,
            "fov_h_deg": round(v.fov_h_deg, 4), "focal_px": round(v.focal_px, 4),
            "principal_point_px": [v.width / 2, v.height / 2],
            "projection": f"pinhole, no distortion; reprojected from a {self.source.projection} image (cv2.remap)",
            "mount": {"kind": "virtual pan-tilt camera at the image's centre of projection",
                      "pose": "forward (cos tilt cos pan, cos tilt sin pan, sin tilt); pan + = left (+Y), tilt + = up"},
            "grid": self.grid.to_dict(),
        }

    def source_info(self) -> dict:
        """The capture metadata's record of this source: file, SHA-256, projection and how it was read."""
        s = self.source
        info = {"file": os.fspath(s.path), "name": self.name, "sha256": self.sha256, "projection": s.projection,
                "size": list(self.source_size), "hfov_deg": round(self.hfov_deg, 4),
                "hfov_from": "panorama" if s.projection == "equirectangular" else
                ("given" if s.hfov_deg is not None else
                 f"estimated: largest face {s.face_width_m} m wide at {s.face_distance_m} m"),
                "person_boxes": [list(b) for b in self.person_boxes], "person_from": self.person_from,
                "source_faces": [list(b) for b in self.source_faces]}
        if s.projection == "pinhole":
            info.update(centre_deg=list(s.centre_deg), outside=s.outside)
        return info


# -- captures ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PhotoCaptureSpec:
    sources: tuple[PhotoSource, ...]
    view: ViewConfig = ViewConfig()
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    jpeg: bool = False
    grid: PoseGrid | None = None  # None: each camera's own (all must agree)
    persons: tuple[int, ...] | None = None  # scene person ids; None: photo_person_id of each file


def photo_person_id(sha256: str) -> int:
    """A photo's person id in captures: PHOTO_PERSON_BASE + (its SHA-256's first 12 hex digits mod 900000).
    Stable per file and far from the sim's persons (0-90)."""
    return PHOTO_PERSON_BASE + int(sha256[:12], 16) % 900_000


_worker_cameras: dict = {}


def _render_chunk(args):
    # A worker builds each camera once; the source it gets is resolved (field of view and person boxes as
    # the parent found them), so no worker re-runs the estimates.
    source, view, detector, grid_dict, jpeg, scene, flats = args
    key = (source, view, detector, scene)
    cam = _worker_cameras.get(key)
    if cam is None:
        _worker_cameras.clear()
        cam = _worker_cameras[key] = PhotoCamera(source, view, detector, PoseGrid.from_dict(grid_dict))
    return [_record(cam, scene, flat, jpeg) for flat in flats]


def _record(cam: PhotoCamera, scene: int, flat: int, jpeg: bool) -> dict:
    pose = cam.grid.pose(cam.grid.unflat(flat))
    frame = cam.render(pose)
    blank = frame.inside == 0 and cam.source.outside == "fill"  # a uniform frame: no face, skip the cascade
    det = None if blank else cam._detector.detect(frame.rgb)
    rec = {"scene": scene, "index": int(flat), "pose": list(pose.values()), "state": to_state(frame.rgb).tobytes(),
           "ratio": None if det is None else float(det.ratio), "box": None if det is None else list(det.box),
           "parts": int(frame.parts)}
    if jpeg:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        rec["jpeg"] = buf.tobytes()
    return rec


def _check_scene(name: str, grid: PoseGrid, recs: list[dict], tau: float = TAU) -> None:
    ratio = np.full(grid.size, np.nan)
    parts = np.zeros(grid.size, np.int64)
    for r in recs:
        if r["ratio"] is not None:
            ratio[r["index"]] = r["ratio"]
        parts[r["index"]] = r["parts"]
    found = int(np.isfinite(ratio).sum())
    if found == 0:
        raise PhotoError(f"{name}: the face detector finds no face at any of the {grid.size} poses")
    with np.errstate(invalid="ignore"):
        success = ratio <= tau
    if not success.any():
        raise PhotoError(f"{name}: a face is detected at {found} poses but centred (D/(H+W) <= {tau}) at none")
    dist = oracle.distances(grid.neighbour_table(grid.action_steps()), success)
    if not ((parts != 0) & ~success & (dist > 0)).any():
        raise PhotoError(f"{name}: no start pose (person visible, face not centred, success reachable)")


def photo_capture(spec: PhotoCaptureSpec, out: Path | None = None, *, workers: int = 1, force: bool = False,
                  progress: bool = True) -> Path:
    """Render every pose of every source into one capture (one scene per source, variant 0, person
    spec.persons or photo_person_id).

    Raises PhotoError on bad input and dataset.DatasetError when `out` exists with other parameters; in
    either case nothing is written. All sources must share one grid (panoramas and outside="fill" photos
    do; a cut photo has its own)."""
    from tqdm import tqdm

    if not spec.sources:
        raise PhotoError("no source image")
    cams = [PhotoCamera(s, spec.view, spec.detector, spec.grid) for s in spec.sources]
    grid = cams[0].grid
    for c in cams[1:]:
        if c.grid != grid:
            raise PhotoError(f"{c.name}: its pose grid {c.grid.shape} differs from {cams[0].name}'s {grid.shape}; "
                             "capture them into separate files")
    try:
        grid.action_steps()
    except ValueError as e:
        raise PhotoError(f"grid does not fit the PTZ actions: {e}") from None
    sources = [c.source_info() for c in cams]
    persons = spec.persons if spec.persons is not None else tuple(photo_person_id(s["sha256"]) for s in sources)
    if len(persons) != len(cams) or len(set(persons)) != len(persons):
        raise PhotoError(f"need one distinct person id per source, got {list(persons)} for {len(cams)} sources "
                         "(the same file twice?)")
    params = {"kind": "photo", "photo_version": PHOTO_VERSION, "sources": [
        {k: v for k, v in s.items() if k not in ("file", "name")} for s in sources],
        "view": asdict(spec.view), "detector": spec.detector.to_dict(), "jpeg": spec.jpeg, "grid": grid.to_dict()}
    if spec.persons is not None:
        params["persons"] = list(persons)
    phash = dataset.params_hash(params)
    out = Path(out) if out else Path("data/captures") / f"ptz-photo-{phash}.mcap"
    if out.exists() and not force:
        try:
            same = dataset.read_meta(out)["params_hash"] == phash
        except dataset.DatasetError:
            same = False
        if same:
            return out
        raise dataset.DatasetError(f"{out} exists and was captured with other parameters (or is unreadable); "
                                   "pass --force to overwrite or choose another --out")
    meta = {
        "format_version": dataset.FORMAT_VERSION, "facefind_version": __version__, "rig": "ptz",
        "grid": grid.to_dict(), "scenes": [{"person": int(p), "variant": 0} for p in persons],
        "persons": {str(p): {"photo": s["name"], "sha256": s["sha256"], "projection": s["projection"]}
                    for p, s in zip(persons, sources, strict=True)},
        "sources": sources, "parts": list(PARTS), "detector": spec.detector.to_dict(),
        "camera": cams[0].camera_info(), "params": params, "params_hash": phash,
    }
    total = len(cams) * grid.size
    bar = tqdm(total=total, desc="capture photo", unit="pose", disable=not progress)
    per_scene: list[list[dict]] = [[] for _ in cams]
    try:
        if workers <= 1:
            for s, cam in enumerate(cams):
                for flat in range(grid.size):
                    per_scene[s].append(_record(cam, s, flat, spec.jpeg))
                    bar.update(1)
        else:
            chunk = 64
            resolved = [replace(c.source, hfov_deg=c.hfov_deg if c.source.projection == "pinhole" else None,
                                person_boxes=tuple(c.person_boxes)) for c in cams]
            jobs = [(resolved[s], spec.view, spec.detector, grid.to_dict(), spec.jpeg, s,
                     list(range(i, min(i + chunk, grid.size))))
                    for s in range(len(cams)) for i in range(0, grid.size, chunk)]
            with mp.get_context("spawn").Pool(workers) as pool:
                for recs in pool.imap_unordered(_render_chunk, jobs):
                    per_scene[recs[0]["scene"]].extend(recs)
                    bar.update(len(recs))
    finally:
        bar.close()
    for cam, recs in zip(cams, per_scene, strict=True):
        _check_scene(cam.name, grid, recs)
    records = [r for recs in per_scene for r in recs]
    try:
        return dataset.write_capture(out, meta, records, total=total)
    except BaseException:
        for tmp in out.parent.glob(out.name + ".tmp*"):  # write_capture's temp file, if it failed midway
            tmp.unlink(missing_ok=True)
        raise


# -- command line -----------------------------------------------------------------------------------------
def add_photo_arguments(p: argparse.ArgumentParser) -> None:
    """The photo flags of `facefind capture` (and of `python -m facefind_common.envs.photo`)."""
    p.add_argument("--photo", type=Path, default=None,
                   help="ptz: capture from a real image instead of the sim (a photo, or with --panorama a 360 "
                        "degree equirectangular panorama)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--panorama", action="store_true", help="--photo is a 2:1 equirectangular 360 degree panorama")
    g.add_argument("--hfov", type=float, default=None, metavar="DEG",
                   help="--photo's horizontal field of view (default: estimated from the largest face, taken to "
                        "be 0.16 m wide at 3 m)")
    p.add_argument("--person-box", action="append", default=None, metavar="X0,Y0,X1,Y1",
                   help="a person in --photo's pixels (repeat for several; default: OpenCV's HOG people detector)")
    p.add_argument("--outside", choices=OUTSIDE, default="cut",
                   help="plain photo: cut the grid to the poses whose view lies inside it (default), or keep the "
                        "whole grid and paint the rest of the sphere in the photo's mean colour (fill) or with "
                        "its nearest edge pixels (edge)")


def source_from_args(args) -> PhotoSource:
    boxes = None if not args.person_box else tuple(parse_box(b) for b in args.person_box)
    return PhotoSource(path=os.fspath(args.photo), projection="equirectangular" if args.panorama else "pinhole",
                       hfov_deg=args.hfov, person_boxes=boxes, outside=args.outside)


def run_capture(args) -> int:
    """`facefind capture --rig ptz --photo FILE ...`: exit 0 with the path and coverage, 2 on bad input."""
    if getattr(args, "rig", "ptz") != "ptz":
        print("facefind capture: error: --photo needs --rig ptz", file=sys.stderr)
        return 2
    if getattr(args, "randomise", None):
        print("facefind capture: error: --randomise is for the sim; a --photo capture shows the photo as it is",
              file=sys.stderr)
        return 2
    workers = getattr(args, "workers", None) or os.cpu_count() or 1
    try:
        spec = PhotoCaptureSpec(sources=(source_from_args(args),), jpeg=bool(getattr(args, "jpeg", False)))
        path = photo_capture(spec, getattr(args, "out", None), workers=workers,
                             force=bool(getattr(args, "force", False)))
    except (PhotoError, dataset.DatasetError) as e:
        print(f"facefind capture: error: {e}", file=sys.stderr)
        return 2
    from facefind_common.envs.capture import coverage_table  # imports the sim (pybullet): only when needed

    data = dataset.load(path)
    print(f"capture: {path} ({data.n_scenes} scene x {data.grid.size} poses, grid {data.grid.shape})")
    print(coverage_table(data))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m facefind_common.envs.photo",
                                description="A PTZ capture from a real photograph or panorama.")
    add_photo_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="output .mcap (default data/captures/ptz-photo-<hash>.mcap)")
    p.add_argument("--jpeg", action="store_true", help="also store the full-resolution frames")
    p.add_argument("--workers", type=int, default=None, help="processes (default: every core)")
    p.add_argument("--force", action="store_true")
    args = p.parse_args(argv)
    if args.photo is None:
        p.error("--photo is required")
    return run_capture(args)


if __name__ == "__main__":
    sys.exit(main())

