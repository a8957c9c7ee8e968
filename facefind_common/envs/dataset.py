"""Capture datasets: every pose of a rig's grid, rendered and detected, for one or more scenes.

A scene is one person in one capture variant (the paper's PTZ rig has a train and a test image of each
person). On disk a capture is one MCAP file, the project's one log format:

- metadata record ``facefind.capture``, key ``json``: rig, grid axes and steps, scenes (person, variant),
  person specs, detector parameters, camera intrinsics, parts, facefind version, and ``params_hash``;
- channel ``/capture/pose`` (message encoding ``msgpack``, schema ``facefind.CapturePose``): one message per
  (scene, pose) with the 84x84 state, the face box or none, the ratio D/(H+W), the visible-parts bitmask
  and, optionally, the full-resolution JPEG.

Loading a 6825-pose MCAP costs seconds, so ``load`` keeps a cache next to it (``<file>.cache.npz``, plain
arrays, ``allow_pickle=False``) keyed by the file's size, mtime and params hash.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from facefind_common import __version__
from facefind_common.core.grid import PoseGrid
from facefind_common.core.mdp import STATE_SIZE, TAU

METADATA_NAME = "facefind.capture"
POSE_TOPIC = "/capture/pose"
FORMAT_VERSION = 1

POSE_SCHEMA = {
    "title": "facefind.CapturePose",
    "description": "One rendered pose of a capture dataset (msgpack map).",
    "type": "object",
    "required": ["scene", "index", "pose", "state", "ratio", "box", "parts"],
    "properties": {
        "scene": {"type": "integer", "description": "index into meta.scenes"},
        "index": {"type": "integer", "description": "flat index into the grid (C order over meta.grid.axes)"},
        "pose": {"type": "array", "items": {"type": "number"}, "description": "pose values, axis order"},
        "state": {"type": "string", "contentEncoding": "binary", "description": "84x84 uint8, row-major"},
        "ratio": {"type": ["number", "null"], "description": "D/(H+W) of the largest face, null if none"},
        "box": {"type": ["array", "null"], "items": {"type": "integer"}, "description": "x, y, w, h"},
        "parts": {"type": "integer", "description": "bitmask over meta.parts visible in the frame"},
        "jpeg": {"type": "string", "contentEncoding": "binary", "description": "optional full frame"},
    },
}


class DatasetError(ValueError):
    """A capture file that is missing, corrupt, or does not fit what the caller needs."""


@dataclass
class CaptureData:
    meta: dict
    states: np.ndarray  # (S, N, 84, 84) uint8
    ratio: np.ndarray  # (S, N) float32, NaN where no face was detected
    boxes: np.ndarray  # (S, N, 4) int32, -1 where no face
    parts: np.ndarray  # (S, N) int64 bitmask
    path: Path | None = None
    jpegs: dict = field(default_factory=dict)  # only when loaded with jpeg=True: (scene, index) -> bytes

    @property
    def grid(self) -> PoseGrid:
        return PoseGrid.from_dict(self.meta["grid"])

    @property
    def n_scenes(self) -> int:
        return self.states.shape[0]

    def success(self, tau: float = TAU) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return self.ratio <= tau  # NaN compares False

    def visible(self) -> np.ndarray:
        return self.parts != 0

    def coverage(self, tau: float = TAU) -> list[dict]:
        """Per scene: fraction of poses with a detection and with success (the README's coverage table)."""
        rows = []
        for s, scene in enumerate(self.meta["scenes"]):
            rows.append({**scene, "detected": float(np.isfinite(self.ratio[s]).mean()),
                         "success": float(self.success(tau)[s].mean()),
                         "visible": float(self.visible()[s].mean())})
        return rows


def params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]


def write_capture(path: Path, meta: dict, records, total: int | None = None) -> Path:
    """Write records (dicts as in POSE_SCHEMA) to an MCAP file; atomically, via a temp file."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"facefind {__version__}")
        schema = w.register_schema("facefind.CapturePose", "jsonschema", json.dumps(POSE_SCHEMA).encode())
        chan = w.register_channel(POSE_TOPIC, "msgpack", schema)
        n = 0
        for rec in records:
            now = time.time_ns()
            w.add_message(chan, log_time=now, publish_time=now, data=msgpack.packb(rec, use_bin_type=True))
            n += 1
        if total is not None and n != total:
            raise DatasetError(f"capture produced {n} poses, expected {total}")
        w.add_metadata(METADATA_NAME, {"json": json.dumps(meta, sort_keys=True)})
        w.finish()
    os.replace(tmp, path)
    return path


def read_meta(path: Path) -> dict:
    from mcap.reader import make_reader

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such capture file")
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                if m.name == METADATA_NAME:
                    meta = json.loads(m.metadata["json"])
                    break
            else:
                raise DatasetError(f"{path}: not a facefind capture (no '{METADATA_NAME}' metadata)")
    except DatasetError:
        raise
    except Exception as e:  # mcap raises many types on corrupt input
        raise DatasetError(f"{path}: unreadable MCAP capture ({type(e).__name__}: {e})") from e
    _check_meta(path, meta)
    return meta


def _check_meta(path: Path, meta: dict) -> None:
    for key in ("format_version", "rig", "grid", "scenes", "parts", "params_hash"):
        if key not in meta:
            raise DatasetError(f"{path}: capture metadata lacks {key!r}")
    if meta["format_version"] != FORMAT_VERSION:
        raise DatasetError(f"{path}: capture format {meta['format_version']}, this facefind reads {FORMAT_VERSION}")
    try:
        PoseGrid.from_dict(meta["grid"])
    except Exception as e:
        raise DatasetError(f"{path}: malformed grid in metadata: {e}") from e


def _cache_key(path: Path, meta: dict) -> str:
    st = path.stat()
    return f"{st.st_size}:{st.st_mtime_ns}:{meta['params_hash']}:{FORMAT_VERSION}"


def load(path: Path, *, jpeg: bool = False, use_cache: bool = True) -> CaptureData:
    """Load and validate a capture. Raises DatasetError with a clear message on any defect."""
    path = Path(path)
    meta = read_meta(path)
    cache = path.with_name(path.name + ".cache.npz")
    key = _cache_key(path, meta)
    if use_cache and not jpeg and cache.exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return CaptureData(meta, z["states"], z["ratio"], z["boxes"], z["parts"], path)
        except Exception:
            pass  # a stale or broken cache is rebuilt from the MCAP, which is the truth
    data = _load_mcap(path, meta, jpeg)
    if use_cache and not jpeg:
        tmp = cache.with_name(cache.name + f".tmp{os.getpid()}.npz")
        np.savez(tmp, key=np.array(key), states=data.states, ratio=data.ratio, boxes=data.boxes, parts=data.parts)
        os.replace(tmp, cache)
    return data


def load_all(paths, *, jpeg: bool = False) -> CaptureData:
    """One capture, or several of one rig and grid as one: their scenes side by side (training on sim and
    real-photo captures together). A (person, variant) in two of them is refused: scenes are selected by it."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    datas = [load(Path(p), jpeg=jpeg) for p in paths]
    if len(datas) == 1:
        return datas[0]
    first = datas[0]
    seen: dict[tuple[int, int], Path] = {}
    for d in datas:
        if d.meta["rig"] != first.meta["rig"] or d.meta["grid"] != first.meta["grid"]:
            raise DatasetError(f"{d.path}: a {d.meta['rig']} capture on grid {d.grid.shape} cannot join "
                               f"{first.path} ({first.meta['rig']}, grid {first.grid.shape})")
        for s in d.meta["scenes"]:
            key = (int(s["person"]), int(s.get("variant", 0)))
            if key in seen:
                raise DatasetError(f"{d.path}: person {key[0]} variant {key[1]} is in {seen[key]} too")
            seen[key] = d.path
    meta = {**first.meta, "scenes": [s for d in datas for s in d.meta["scenes"]],
            "persons": {k: v for d in datas for k, v in d.meta.get("persons", {}).items()},
            "merged_from": [{"path": str(d.path), "params_hash": d.meta.get("params_hash")} for d in datas]}
    jpegs = {}
    offset = 0
    for d in datas:
        jpegs.update({(s + offset, i): b for (s, i), b in d.jpegs.items()})
        offset += d.n_scenes
    return CaptureData(meta, *(np.concatenate([getattr(d, k) for d in datas]) for k in
                               ("states", "ratio", "boxes", "parts")), first.path, jpegs)


def _load_mcap(path: Path, meta: dict, jpeg: bool) -> CaptureData:
    from mcap.reader import make_reader

    grid = PoseGrid.from_dict(meta["grid"])
    n_scenes, size = len(meta["scenes"]), grid.size
    states = np.zeros((n_scenes, size, STATE_SIZE, STATE_SIZE), np.uint8)
    ratio = np.full((n_scenes, size), np.nan, np.float32)
    boxes = np.full((n_scenes, size, 4), -1, np.int32)
    parts = np.zeros((n_scenes, size), np.int64)
    seen = np.zeros((n_scenes, size), bool)
    jpegs = {}
    try:
        with open(path, "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=[POSE_TOPIC]):
                rec = msgpack.unpackb(message.data, raw=False)
                s, i = int(rec["scene"]), int(rec["index"])
                if not (0 <= s < n_scenes and 0 <= i < size):
                    raise DatasetError(f"{path}: pose record (scene {s}, index {i}) outside the grid {grid.shape}")
                if seen[s, i]:
                    raise DatasetError(f"{path}: duplicate pose record (scene {s}, index {i})")
                state = rec["state"]
                if not isinstance(state, bytes) or len(state) != STATE_SIZE * STATE_SIZE:
                    raise DatasetError(f"{path}: pose (scene {s}, index {i}) has a state that is not 84x84 uint8")
                states[s, i] = np.frombuffer(state, np.uint8).reshape(STATE_SIZE, STATE_SIZE)
                if rec["ratio"] is not None:
                    ratio[s, i] = float(rec["ratio"])
                    boxes[s, i] = rec["box"]
                parts[s, i] = int(rec["parts"])
                seen[s, i] = True
                if jpeg and rec.get("jpeg"):
                    jpegs[(s, i)] = rec["jpeg"]
    except DatasetError:
        raise
    except Exception as e:
        raise DatasetError(f"{path}: corrupt capture ({type(e).__name__}: {e})") from e
    missing = int((~seen).sum())
    if missing:
        raise DatasetError(f"{path}: {missing} of {seen.size} poses are missing (truncated or partial capture)")
    return CaptureData(meta, states, ratio, boxes, parts, path, jpegs)
