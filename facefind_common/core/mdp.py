"""The paper's MDP (section 2): state, actions (Table 1), face detector, reward, termination.

Everything here is rig-agnostic: a rig supplies RGB frames and a pose range, this module turns a frame
into the 84x84 state and the detection into the reward.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

STATE_SIZE = 84
TAU = 0.0625  # paper section 2.2, "set empirically"
MAX_STEPS = 20  # paper section 2.2, cap on searching steps
N_ACTIONS = 8

REWARD_SUCCESS = 1.0
REWARD_OUT_OF_RANGE = -1.0
REWARD_STEP = -0.05


@dataclass(frozen=True)
class Action:
    """One row of Table 1: a move of one pose axis by `delta` (metres or radians)."""

    number: int  # 1-based, as in the paper
    axis: str
    delta: float
    label: str


# Table 1, simulated column. Arm pose axes: y (m), z (m), theta (rad, rotation about the world Y axis;
# positive tilts the camera up).
ARM_ACTIONS: tuple[Action, ...] = (
    Action(1, "y", +0.1, "+0.1 m along Y"),
    Action(2, "y", -0.1, "-0.1 m along Y"),
    Action(3, "z", +0.05, "+0.05 m along Z"),
    Action(4, "z", -0.05, "-0.05 m along Z"),
    Action(5, "theta", +math.pi / 32, "+pi/32 rad around Y"),
    Action(6, "theta", +math.pi / 8, "+pi/8 rad around Y"),
    Action(7, "theta", -math.pi / 32, "-pi/32 rad around Y"),
    Action(8, "theta", -math.pi / 8, "-pi/8 rad around Y"),
)

# Table 1, PTZ column. Correction: the paper lists +4pi/75 pan twice (rows 6 and 8) and no -pi/75; we use
# the symmetric set -4pi/75, -pi/75, +pi/75, +4pi/75 for rows 5-8, mirroring the tilt rows 1-4.
PTZ_ACTIONS: tuple[Action, ...] = (
    Action(1, "tilt", -4 * math.pi / 75, "-4pi/75 rad tilt"),
    Action(2, "tilt", -math.pi / 75, "-pi/75 rad tilt"),
    Action(3, "tilt", +math.pi / 75, "+pi/75 rad tilt"),
    Action(4, "tilt", +4 * math.pi / 75, "+4pi/75 rad tilt"),
    Action(5, "pan", -4 * math.pi / 75, "-4pi/75 rad pan"),
    Action(6, "pan", -math.pi / 75, "-pi/75 rad pan (paper: +4pi/75, corrected)"),
    Action(7, "pan", +math.pi / 75, "+pi/75 rad pan"),
    Action(8, "pan", +4 * math.pi / 75, "+4pi/75 rad pan (paper row 8)"),
)

ACTIONS = {"arm": ARM_ACTIONS, "ptz": PTZ_ACTIONS}


@dataclass(frozen=True)
class DetectorConfig:
    """OpenCV Haar frontal-face cascade, run on the full-resolution frame. All parameters live here."""

    cascade: str = "haarcascade_frontalface_default.xml"
    scale_factor: float = 1.1
    min_neighbors: int = 3
    min_size: tuple[int, int] = (20, 20)
    max_size: tuple[int, int] = (0, 0)  # (0, 0) = no limit
    equalize_hist: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Detection:
    """The largest detected face, in full-frame pixels, and its centring ratio D/(H+W)."""

    box: tuple[int, int, int, int]  # x, y, w, h
    ratio: float


class FaceDetector:
    """Wraps cv2.CascadeClassifier. Picks the largest face when there are several (paper: 'the' face)."""

    def __init__(self, config: DetectorConfig | None = None):
        self.config = config or DetectorConfig()
        path = self.config.cascade
        if not path.startswith("/"):
            path = cv2.data.haarcascades + path
        self._cascade = cv2.CascadeClassifier(path)
        if self._cascade.empty():
            raise FileNotFoundError(f"cannot load Haar cascade {path!r}")

    def detect(self, rgb: np.ndarray) -> Detection | None:
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        if self.config.equalize_hist:
            gray = cv2.equalizeHist(gray)
        c = self.config
        boxes = self._cascade.detectMultiScale(
            gray, scaleFactor=c.scale_factor, minNeighbors=c.min_neighbors,
            minSize=tuple(c.min_size), maxSize=tuple(c.max_size),
        )
        if len(boxes) == 0:
            return None
        x, y, w, h = (int(v) for v in max(boxes, key=lambda b: int(b[2]) * int(b[3])))
        height, width = gray.shape[:2]
        return Detection((x, y, w, h), centring_ratio((x, y, w, h), width, height))


def centring_ratio(box: tuple[int, int, int, int], width: int, height: int) -> float:
    """D / (H + W): distance from face centre to image centre over the image's height plus width."""
    x, y, w, h = box
    d = math.hypot(x + w / 2 - width / 2, y + h / 2 - height / 2)
    return d / (width + height)


def is_success(ratio: float | None, tau: float = TAU) -> bool:
    return ratio is not None and ratio <= tau


def reward(next_ratio: float | None, out_of_range: bool, tau: float = TAU) -> float:
    """R(s, a) of section 2.2, evaluated on the state the action leads to."""
    if out_of_range:
        return REWARD_OUT_OF_RANGE
    if is_success(next_ratio, tau):
        return REWARD_SUCCESS
    return REWARD_STEP


def to_state(rgb: np.ndarray) -> np.ndarray:
    """Section 2.1: RGB -> grayscale -> 84x84, uint8."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    return cv2.resize(gray, (STATE_SIZE, STATE_SIZE), interpolation=cv2.INTER_AREA)


def short_action_label(rig: str | None, action: int) -> str:
    """Table 1, short: '+0.1 m Y', '+pi/32 rot', '-pi/75 tilt'."""
    table = ACTIONS.get(rig or "arm", ACTIONS["arm"])
    if not 0 <= action < len(table):
        return f"action {action + 1}"
    label = table[action].label.split(" (")[0]
    label = label.replace(" along ", " ").replace(" rad around Y", " rot").replace(" rad ", " ")
    return f"{action + 1}: {label}"
