"""Episodes back from their Transitions segments, and drawn: the one rebuild and the one drawing (the paper's
Fig 8) that `facefind inspect --episode`, `facefind find` and the report share.

An actor cuts an episode into segments of at most T steps; each segment after the first starts on the frame
the previous one ended on (frames are T+1 per segment), so joining keeps the first segment's frames whole
and drops the repeated first frame of each later one. Faces (normalised x, y, w, h per frame, NaN rows where
no face) follow the frames; an episode has them only if every segment carries them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from facefind_common.transport import wire


@dataclass
class EpisodeFrames:
    """One episode's frames with what happened at each step, as joined from a recording or built by a caller."""

    rig: str
    actor: str
    episode: int
    frames: np.ndarray  # (T+1, 84, 84) uint8
    actions: np.ndarray  # (T,)
    rewards: np.ndarray  # (T,)
    terminated: bool
    truncated: bool
    faces: np.ndarray | None  # (T+1, 4) x, y, w, h in [0, 1], NaN where no face; None if not recorded
    complete: bool  # False: the recording lacks the episode's end (or a middle segment)
    weights_version: int = -1  # of the last step (-1: not known)


def join_segments(segments: Sequence[wire.Transitions]) -> EpisodeFrames:
    """One episode from its consecutive segments, the first at step 0 (the caller checks the chain)."""
    if not segments:
        raise ValueError("no segments to join")
    first, last = segments[0], segments[-1]
    faces = [getattr(s, "faces", None) for s in segments]
    terminated, truncated = bool(last.terminated[-1]), bool(last.truncated[-1])
    return EpisodeFrames(
        rig=first.rig, actor=first.actor, episode=first.episode,
        frames=np.concatenate([first.frames] + [s.frames[1:] for s in segments[1:]]),
        actions=np.concatenate([s.actions for s in segments]),
        rewards=np.concatenate([s.rewards for s in segments]),
        terminated=terminated, truncated=truncated,
        faces=None if any(f is None for f in faces) else np.concatenate(
            [np.asarray(faces[0])] + [np.asarray(f)[1:] for f in faces[1:]]).astype(np.float32),
        complete=terminated or truncated, weights_version=int(last.weights_version[-1]))


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        return ImageFont.load_default()


def annotated_frames(ep: EpisodeFrames, scale: int = 3) -> list[Any]:
    """One PIL image per frame: the frame upscaled (nearest), the image centre and the tau circle (radius
    tau * (H + W) of the state, as in the live view: green when the face centre lies inside, yellow
    otherwise), the face box if recorded (green inside, red outside), and a caption with the step, the
    action taken from this frame and the reward it earned (the last frame: how it ended)."""
    from PIL import Image, ImageDraw

    from facefind_common.core.mdp import TAU, short_action_label

    size = 84 * scale
    caption_h = 3 * (4 * scale + 4) + 6
    font = _font(4 * scale)
    c, radius, cross, thin = size / 2, TAU * 2 * size, 3 * scale, max(1, scale // 2)
    images = []
    total = 0.0
    for i, frame in enumerate(ep.frames):
        img = Image.new("RGB", (size, size + caption_h), (255, 255, 255))
        img.paste(Image.fromarray(np.asarray(frame, np.uint8), "L").resize((size, size), Image.NEAREST).convert("RGB"))
        draw = ImageDraw.Draw(img)
        box = None
        if ep.faces is not None and i < len(ep.faces) and np.isfinite(ep.faces[i]).all():
            box = tuple(float(v) * size for v in ep.faces[i])
        inside = box is not None and math.hypot(box[0] + box[2] / 2 - c, box[1] + box[3] / 2 - c) <= radius
        draw.line([c - cross, c, c + cross, c], fill=(255, 255, 255), width=thin)
        draw.line([c, c - cross, c, c + cross], fill=(255, 255, 255), width=thin)
        draw.ellipse([c - radius, c - radius, c + radius, c + radius], outline=(0, 220, 0) if inside else (255, 210, 0),
                     width=thin)
        if box is not None:
            x, y, w, h = box
            draw.rectangle([x, y, x + w, y + h], outline=(0, 220, 0) if inside else (240, 50, 50), width=max(1, scale))
        if i < len(ep.actions):
            a = int(ep.actions[i])
            total += float(ep.rewards[i])
            text = [f"t={i}", short_action_label(ep.rig, a), f"reward {float(ep.rewards[i]):+.2f}"]
        else:
            end = "terminated" if ep.terminated else "truncated" if ep.truncated else "(recording ends)"
            text = [f"t={i}  {end}", f"return {total:+.2f}", ""]
        for row, line in enumerate(text):
            draw.text((3, size + 3 + row * (4 * scale + 4)), line, fill=(0, 0, 0), font=font)
        images.append(img)
    return images


def episode_strip(images: list[Any], cols: int = 7) -> Any:
    """The frames side by side, `cols` a row, on white (a PIL image)."""
    from PIL import Image

    w, h = images[0].size
    cols = max(1, min(cols, len(images)))
    rows = math.ceil(len(images) / cols)
    gap = 4
    strip = Image.new("RGB", (cols * w + (cols - 1) * gap, rows * h + (rows - 1) * gap), (255, 255, 255))
    for i, img in enumerate(images):
        strip.paste(img, ((i % cols) * (w + gap), (i // cols) * (h + gap)))
    return strip


def fig8(episodes: Sequence[EpisodeFrames], max_frames: int = 12, scale: int = 2, title: str | None = None) -> Any:
    """The paper's Fig 8 as one PIL image: one row per episode, its frames drawn as `annotated_frames` draws
    them (what `facefind inspect --episode` exports), a longer episode shown by its first frames and its last."""
    from PIL import Image, ImageDraw

    rows = []
    for ep in episodes:
        images = annotated_frames(ep, scale)
        if len(images) > max_frames:
            images = images[:max_frames - 1] + [images[-1]]
        rows.append((f"{ep.actor}  episode {ep.episode}  {len(ep.actions)} steps", episode_strip(images, len(images))))
    font = _font(5 * scale)
    label_h, gap = 6 * scale + 6, 6 * scale
    title_h = label_h + gap if title else 0
    width = max(strip.size[0] for _, strip in rows)
    height = title_h + sum(label_h + strip.size[1] + gap for _, strip in rows)
    out = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(out)
    y = 0
    if title:
        draw.text((3, 3), title, fill=(0, 0, 0), font=font)
        y = title_h
    for label, strip in rows:
        draw.text((3, y + 3), label, fill=(0, 0, 0), font=font)
        out.paste(strip, (0, y + label_h))
        y += label_h + strip.size[1] + gap
    return out
