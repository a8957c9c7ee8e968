"""`facefind capture`: render a rig's whole pose grid for a set of scenes into a capture dataset.

Rendering is the slow part, so poses are split into chunks rendered by a process pool (spawn: a pybullet
client or a Zenoh session must never be inherited by fork). Each worker keeps one rig per scene.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from facefind_common import __version__
from facefind_common.core.grid import PoseGrid, grid_for
from facefind_common.core.mdp import DetectorConfig, FaceDetector, to_state
from facefind_common.envs import dataset
from facefind_common.utils.cliargs import parse_person_ids

if TYPE_CHECKING:  # importing facefind_common.sim loads pybullet, whose banner would reach every --help
    from facefind_common.sim.randomise import Randomisation, SceneDraw


@dataclass(frozen=True)
class CaptureSpec:
    rig: str
    persons: tuple[int, ...]
    variants: tuple[int, ...] = (0,)
    fine_tilt: bool = False  # ptz only: the paper's 13pi/8748 tilt step
    width: int | None = None
    height: int | None = None
    jpeg: bool = False
    detector: DetectorConfig = DetectorConfig()
    randomise: Randomisation | None = None  # sim/randomise.py: one draw per scene, fixed by seed
    seed: int = 0

    @property
    def grid(self) -> PoseGrid:
        return grid_for(self.rig, self.fine_tilt)

    @property
    def scenes(self) -> list[dict]:
        return [{"person": p, "variant": v} for p in self.persons for v in self.variants]

    def params(self) -> dict:
        from facefind_common import sim

        d = asdict(self)
        if self.randomise is None or not self.randomise.active:  # unrandomised captures keep their hash
            d.pop("randomise")
            d.pop("seed")
        else:
            from facefind_common.sim.randomise import PEOPLE_VERSION

            d["people_version"] = PEOPLE_VERSION  # bumped whenever lifelike frames change
        d["scene_version"] = getattr(sim, "SCENE_VERSION", 1)  # a scene change invalidates old captures
        return d

    def default_path(self, root: Path = Path("data/captures")) -> Path:
        return root / f"{self.rig}-{dataset.params_hash(self.params())}.mcap"


def scene_draw_for(spec: CaptureSpec, scene_idx: int) -> SceneDraw | None:
    """The randomisation draw of one scene: seeded by (seed, person, variant), the person's look by (seed,
    person) alone, so a person wears the same in both variants and chunks rendered anywhere agree."""
    if spec.randomise is None or not spec.randomise.active:
        return None
    scene = spec.scenes[scene_idx]
    from facefind_common.sim.randomise import scene_draw

    return scene_draw(spec.randomise, np.random.default_rng([spec.seed, scene["person"], scene["variant"]]),
                      np.random.default_rng([spec.seed, scene["person"]]))


_worker_rigs: dict = {}
_worker_detector: FaceDetector | None = None


def _render_chunk(args):
    spec, scene_idx, flat_indices = args
    from facefind_common import sim

    global _worker_detector
    if _worker_detector is None:
        _worker_detector = FaceDetector(spec.detector)
    scene = spec.scenes[scene_idx]
    key = (spec.rig, scene["person"], scene["variant"], spec.width, spec.height)
    draw = scene_draw_for(spec, scene_idx)
    if key not in _worker_rigs:
        _worker_rigs[key] = sim.make_rig(spec.rig, scene["person"], scene["variant"], spec.width, spec.height,
                                         draw=draw if draw is not None and spec.randomise.changes_scene else None)
    rig = _worker_rigs[key]
    grid = spec.grid
    out = []
    for flat in flat_indices:
        pose = grid.pose(grid.unflat(flat))
        frame = rig.render(pose)
        rgb = frame.rgb
        if draw is not None:  # the camera's side (noise, blur, JPEG, exposure): per pose, from the seed
            rng = np.random.default_rng([spec.seed, scene["person"], scene["variant"], int(flat)])
            from facefind_common.sim.randomise import apply_image

            rgb = apply_image(rgb, draw, rng)
        det = _worker_detector.detect(rgb)
        rec = {
            "scene": scene_idx, "index": int(flat), "pose": list(pose.values()),
            "state": to_state(rgb).tobytes(),
            "ratio": None if det is None else float(det.ratio),
            "box": None if det is None else list(det.box),
            "parts": int(frame.parts),
        }
        if spec.jpeg:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            rec["jpeg"] = buf.tobytes()
        out.append(rec)
    return out


def capture(spec: CaptureSpec, out: Path | None = None, *, workers: int | None = None, force: bool = False,
            progress: bool = True) -> Path:
    """Render `spec` into an MCAP capture at `out` (default: data/captures/<rig>-<hash>.mcap).

    Re-running with the same parameters re-uses the file; an existing file made with other parameters is
    refused unless `force`.
    """
    from tqdm import tqdm

    from facefind_common import sim

    out = Path(out) if out else spec.default_path()
    params = spec.params()
    phash = dataset.params_hash(params)
    if out.exists() and not force:
        try:
            meta = dataset.read_meta(out)
        except dataset.DatasetError:
            meta = None
        if meta is not None and meta["params_hash"] == phash:
            return out
        raise dataset.DatasetError(
            f"{out} exists and was captured with other parameters (or is unreadable); "
            "pass --force to overwrite or choose another --out")
    grid = spec.grid
    workers = workers or os.cpu_count() or 1
    probe = sim.make_rig(spec.rig, spec.persons[0], spec.variants[0], spec.width, spec.height)
    camera = probe.camera_info()
    probe.close()
    meta = {
        "format_version": dataset.FORMAT_VERSION, "facefind_version": __version__, "rig": spec.rig,
        "grid": grid.to_dict(), "scenes": spec.scenes,
        "persons": {str(p): sim.person_spec(p) for p in spec.persons},
        "parts": list(sim.PARTS), "detector": spec.detector.to_dict(), "camera": camera,
        "params": params, "params_hash": phash,
        **({"scene_draws": [scene_draw_for(spec, s).to_dict() for s in range(len(spec.scenes))]}
           if spec.randomise is not None and spec.randomise.active else {}),
    }
    chunk = 64
    jobs = [(spec, s, list(range(i, min(i + chunk, grid.size))))
            for s in range(len(spec.scenes)) for i in range(0, grid.size, chunk)]
    total = len(spec.scenes) * grid.size

    def records():
        bar = tqdm(total=total, desc=f"capture {spec.rig}", unit="pose", disable=not progress)
        if workers <= 1:
            results = map(_render_chunk, jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(workers)
            results = pool.imap_unordered(_render_chunk, jobs)
        try:
            for recs in results:
                yield from recs
                bar.update(len(recs))
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
                pool.join()

    return dataset.write_capture(out, meta, records(), total=total)


def parse_persons(text: str) -> tuple[int, ...]:
    """'0-4,7' -> (0, 1, 2, 3, 4, 7); the one parser is cliargs.parse_person_ids (ValueError says what is wrong)."""
    return parse_person_ids(text)


def format_persons(persons) -> str:
    """(0, 1, 2, 3, 4, 7) -> '0-4,7' (parse_persons' inverse up to order)."""
    ids = sorted(set(int(p) for p in persons))
    runs: list[str] = []
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        runs.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ",".join(runs)


def coverage_table(data: dataset.CaptureData) -> str:
    rows = data.coverage()
    lines = ["| person | variant | visible | detected | success |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['person']} | {r['variant']} | {r['visible']:.3f} | {r['detected']:.3f} | "
                     f"{r['success']:.3f} |")
    det = np.mean([r["detected"] for r in rows])
    suc = np.mean([r["success"] for r in rows])
    lines.append(f"| mean | | | {det:.3f} | {suc:.3f} |")
    return "\n".join(lines)
