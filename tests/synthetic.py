"""Hand-made capture datasets for tests: small grids with known success poses, written as real MCAP files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from facefind_common.core.grid import Axis, PoseGrid
from facefind_common.core.mdp import TAU
from facefind_common.envs import dataset


def small_arm_grid() -> PoseGrid:
    return PoseGrid("arm", (Axis("y", -0.15, 0.05, 7, "m"), Axis("z", 0.1, 0.05, 3, "m"),
                            Axis("theta", -8 * math.pi / 64, math.pi / 64, 17, "rad")))


def small_ptz_grid(n: int = 9) -> PoseGrid:
    return PoseGrid("ptz", (Axis("pan", -4 * math.pi / 75, math.pi / 75, n, "rad"),
                            Axis("tilt", -4 * math.pi / 75, math.pi / 75, n, "rad")))


def draw_state(index: tuple[int, ...], shape: tuple[int, ...]) -> np.ndarray:
    """A frame that encodes the pose: a bright square whose position follows the first and last axes."""
    img = np.full((84, 84), 30, np.uint8)
    r = int(8 + 66 * index[-1] / max(shape[-1] - 1, 1))
    c = int(8 + 66 * index[0] / max(shape[0] - 1, 1))
    img[max(r - 6, 0):r + 6, max(c - 6, 0):c + 6] = 220
    if len(index) == 3:
        img[:6, : 10 + 20 * index[1]] = 120
    return img


def make_capture(path: Path, grid: PoseGrid, ratio_fn, parts_fn=None, scenes=None, meta_extra=None) -> Path:
    """ratio_fn(index tuple, scene) -> ratio or None; parts_fn(index, scene) -> bitmask (default: visible)."""
    scenes = scenes or [{"person": 0, "variant": 0}]
    parts_fn = parts_fn or (lambda idx, s: 1)

    def records():
        for s in range(len(scenes)):
            for flat in range(grid.size):
                idx = grid.unflat(flat)
                ratio = ratio_fn(idx, s)
                yield {"scene": s, "index": flat, "pose": list(grid.pose(idx).values()),
                       "state": draw_state(idx, grid.shape).tobytes(), "ratio": ratio,
                       "box": None if ratio is None else [10, 10, 30, 30], "parts": int(parts_fn(idx, s))}

    meta = {"format_version": dataset.FORMAT_VERSION, "facefind_version": "test", "rig": grid.rig,
            "grid": grid.to_dict(), "scenes": scenes, "persons": {}, "parts": ["face", "body"],
            "detector": {}, "camera": {}, "params": {"synthetic": str(path)},
            "params_hash": dataset.params_hash({"synthetic": str(path)})}
    if meta_extra:
        meta.update(meta_extra)
    return dataset.write_capture(path, meta, records(), total=len(scenes) * grid.size)


def centred_at(target: tuple[int, ...], scale: float = 0.04):
    """ratio grows with the grid distance from `target`; exactly TAU one step away along the last axis."""
    def fn(idx, s):
        d = math.dist(idx, target)
        if d > 6:
            return None  # face out of view
        return 0.0 if d == 0 else (TAU if d == 1 else scale * d + TAU)
    return fn
