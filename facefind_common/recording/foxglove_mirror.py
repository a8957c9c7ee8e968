"""What one Transitions frame looks like in Foxglove, live (services/liveview) and recorded (services/recorder).

Both write the same topics with the same typed schemas, so one layout (docs/foxglove-layout.json) shows both:
- `facefind/<rig>/transitions/<src>/image`: foxglove.CompressedImage (protobuf), the 84x84 state as JPEG;
- `facefind/<rig>/transitions/<src>/annotations`: foxglove.ImageAnnotations (protobuf): the face box, the image
  centre (cross), the tau circle (radius tau * (H + W) = 10.5 px of the 84x84 state) and the chosen action as
  text; box and circle are green when the face centre lies inside the circle (box red, circle yellow otherwise);
- `facefind/<rig>/transitions/<src>/step`: JSON (facefind.LiveStep): action, reward, outcome, poses, ...
Here only what both need: topic names, the messages of one frame, and the schema a recorder registers for them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from foxglove.messages import (
    CircleAnnotation,
    Color,
    CompressedImage,
    ImageAnnotations,
    Point2,
    PointsAnnotation,
    PointsAnnotationType,
    TextAnnotation,
    Timestamp,
)

from facefind_common.core.mdp import ACTIONS, STATE_SIZE, TAU
from facefind_common.recording.mcaplog import STEP_SCHEMA, STEP_SCHEMA_NAME  # noqa: F401 - the step topic's schema
from facefind_common.transport import bus, wire

SIDE = STATE_SIZE  # the state is SIDE x SIDE pixels
TAU_RADIUS = TAU * (SIDE + SIDE)  # D / (H + W) <= tau: a circle of tau * (H + W) pixels around the centre

GREEN = Color(r=0.1, g=0.9, b=0.2, a=1.0)
RED = Color(r=0.95, g=0.2, b=0.2, a=1.0)
YELLOW = Color(r=1.0, g=0.85, b=0.1, a=1.0)
WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)
SHADE = Color(r=0.0, g=0.0, b=0.0, a=0.6)
NONE = Color(r=0.0, g=0.0, b=0.0, a=0.0)

JPEG_QUALITY = 80  # 480 bytes a frame for the 84x84 states, within 1 grey level of them (docs/recording.md)


# ---------------------------------------------------------------------------------------------------------
# Topics


def frame_topics(transitions_key: str) -> tuple[str, str, str]:
    """A transitions key's three per-frame mirrors: <key>/image, <key>/annotations, <key>/step (the recorder
    and the live view write the same)."""
    return f"{transitions_key}/image", f"{transitions_key}/annotations", f"{transitions_key}/step"


def image_topic(rig: str, source: str) -> str:
    return frame_topics(bus.transitions_key(rig, source))[0]


def annotations_topic(rig: str, source: str) -> str:
    return frame_topics(bus.transitions_key(rig, source))[1]


def step_topic(rig: str, source: str) -> str:
    return frame_topics(bus.transitions_key(rig, source))[2]


def plot_topic(key: str) -> str:
    return f"{key}/plot"


def plot_values(msg: wire.Message) -> dict[str, float | int | bool] | None:
    """The numeric fields of a message for Foxglove's plot panel, or None if it has none worth plotting."""
    if isinstance(msg, wire.Stats):
        values = msg.values
    elif isinstance(msg, wire.EpisodeStats):
        values = {"episode": msg.episode, "steps": msg.steps, "episode_return": msg.episode_return,
                  "success": msg.success, "epsilon": msg.epsilon, "weights_version": msg.weights_version}
    elif isinstance(msg, wire.EvalResult):
        values = {"iteration": msg.iteration, "avg_steps": msg.avg_steps, "avg_reward": msg.avg_reward,
                  "success_rate": msg.success_rate, "optimality_gap": msg.optimality_gap}
    else:
        return None
    numeric = {k: v for k, v in values.items() if isinstance(v, bool | int | float)}
    return numeric or None


def protobuf_schema(message_type: type) -> tuple[str, bytes]:
    """(name, serialized FileDescriptorSet) of a foxglove.messages type: what an MCAP file registers with
    schema encoding "protobuf" (the SDK's own schema, so a recording and the live view agree byte for byte)."""
    schema = message_type.get_schema()
    if schema.encoding != "protobuf":
        raise ValueError(f"{schema.name}: the SDK gives a {schema.encoding!r} schema, not protobuf")
    return schema.name, bytes(schema.data)


# ---------------------------------------------------------------------------------------------------------
# What one frame shows


def timestamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def frame_id(msg: wire.Transitions, i: int) -> str:
    return f"{msg.actor}/episode-{msg.episode}/step-{msg.first_step + i}"


def action_label(rig: str, action: int) -> str:
    """Table 1's row (1-based) and what it does, for the wire's 0-based action index."""
    table = ACTIONS.get(rig, ())
    return f"a{action + 1}: {table[action].label}" if 0 <= action < len(table) else f"a{action + 1}"


def face_box(msg: wire.Transitions, i: int) -> tuple[float, float, float, float] | None:
    """The face box of frame i in state pixels (x, y, w, h), or None (none detected or none sent)."""
    if msg.faces is None:
        return None
    box = msg.faces[i]
    if np.isnan(box).any():
        return None
    x, y, w, h = (float(v) * SIDE for v in box)
    return x, y, w, h


def centring_ratio(box: tuple[float, float, float, float] | None) -> float | None:
    """D / (H + W) of the 84x84 state: the MDP's criterion when the full frame is square."""
    if box is None:
        return None
    x, y, w, h = box
    return math.hypot(x + w / 2 - SIDE / 2, y + h / 2 - SIDE / 2) / (SIDE + SIDE)


def frame_action(msg: wire.Transitions, i: int) -> int | None:
    """The action taken from frame i (None for the segment's last frame: its step is in the next segment)."""
    return int(msg.actions[i]) if i < msg.n_steps else None


def annotations(rig: str, msg: wire.Transitions, i: int, ts: Timestamp) -> ImageAnnotations:
    box = face_box(msg, i)
    ratio = centring_ratio(box)
    inside = ratio is not None and ratio <= TAU
    c = SIDE / 2
    cross = 3.0
    points = [PointsAnnotation(timestamp=ts, type=PointsAnnotationType.LineList, thickness=1.0, outline_color=WHITE,
                               points=[Point2(x=c - cross, y=c), Point2(x=c + cross, y=c),
                                       Point2(x=c, y=c - cross), Point2(x=c, y=c + cross)])]
    if box is not None:
        x, y, w, h = box
        points.append(PointsAnnotation(
            timestamp=ts, type=PointsAnnotationType.LineLoop, thickness=1.0, outline_color=GREEN if inside else RED,
            points=[Point2(x=x, y=y), Point2(x=x + w, y=y), Point2(x=x + w, y=y + h), Point2(x=x, y=y + h)]))
    circles = [CircleAnnotation(timestamp=ts, position=Point2(x=c, y=c), diameter=2 * TAU_RADIUS, thickness=1.0,
                                outline_color=GREEN if inside else YELLOW, fill_color=NONE)]
    action = frame_action(msg, i)
    if action is None:  # an episode's last frame
        text = "episode end: " + ("success" if msg.terminated[-1] and msg.rewards[-1] > 0 else
                                  "out of range" if msg.terminated[-1] else "step limit")
    else:
        text = f"{action_label(rig, action)}  r {float(msg.rewards[i]):+.2f}"
    texts = [TextAnnotation(timestamp=ts, position=Point2(x=1.0, y=SIDE - 2.0), text=text, font_size=6.0,
                            text_color=WHITE, background_color=SHADE),
             TextAnnotation(timestamp=ts, position=Point2(x=1.0, y=7.0), font_size=6.0, text_color=WHITE,
                            background_color=SHADE, text=f"{msg.actor} ep {msg.episode} step {msg.first_step + i}")]
    return ImageAnnotations(timestamp=ts, circles=circles, points=points, texts=texts)


def jpeg(frame: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def compressed_image(msg: wire.Transitions, i: int, ts: Timestamp, quality: int = JPEG_QUALITY) -> CompressedImage:
    """Frame i of a segment as a JPEG foxglove.CompressedImage."""
    return CompressedImage(timestamp=ts, frame_id=frame_id(msg, i), data=jpeg(np.asarray(msg.frames[i]), quality),
                           format="jpeg")


def bridge_pose(pose: np.ndarray) -> dict:
    """Pan/tilt of a ptz pose in radians, in EVI-D70 VISCA units (the bridge's default signs) and the paper's
    soft limits, both ways."""
    from facefind_common.camera.visca import EVI_D70, PAPER_LIMITS

    pan, tilt = float(pose[0]), float(pose[1])
    (p0, p1), (t0, t1) = PAPER_LIMITS.units(EVI_D70)
    # the bridge maps MDP pan q to VISCA units pan_sign * q with pan_sign -1 (services/ptz_bridge/bridge.py)
    return {"pan_rad": pan, "tilt_rad": tilt, "pan_units": EVI_D70.rad_to_units(-pan),
            "tilt_units": EVI_D70.rad_to_units(tilt),
            "soft_limits": {"pan_rad": list(PAPER_LIMITS.pan_rad), "tilt_rad": list(PAPER_LIMITS.tilt_rad),
                            "pan_units": sorted((-p0, -p1)), "tilt_units": [t0, t1]}}


def step_record(rig: str, msg: wire.Transitions, i: int, q: np.ndarray | None, q_version: int | None) -> dict:
    action = frame_action(msg, i)
    box = face_box(msg, i)
    ratio = centring_ratio(box)
    out: dict = {
        "source": msg.actor, "episode": msg.episode, "step": msg.first_step + i, "real": msg.real,
        "action": None if action is None else action + 1,
        "action_label": None if action is None else action_label(rig, action),
        "reward": None if action is None else float(msg.rewards[i]),
        "terminated": bool(msg.terminated[i]) if action is not None else None,
        "truncated": bool(msg.truncated[i]) if action is not None else None,
        "outcome": None, "weights_version": None if action is None else int(msg.weights_version[i]),
        "face": box is not None, "ratio": ratio, "centred": ratio is not None and ratio <= TAU,
        "q_values": None if q is None else [float(v) for v in q], "q_version": q_version,
        "q_argmax": None if q is None else int(np.argmax(q)) + 1,
    }
    if action is not None and msg.terminated[i]:  # the MDP ends an episode on success (+1) or out of range (-1)
        out["outcome"] = "success" if msg.rewards[i] > 0 else "out_of_range"
    elif action is not None and msg.truncated[i]:
        out["outcome"] = "truncated"  # the step limit
    if msg.poses is not None:
        out["pose"] = [float(v) for v in msg.poses[i]]
        if msg.real and rig == "ptz" and msg.poses.shape[1] >= 2:
            out["ptz"] = bridge_pose(msg.poses[i])
    return out
