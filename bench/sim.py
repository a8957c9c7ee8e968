"""Live-sim figures for facefind_common.sim.

    python bench/sim.py                 # frames/s per core: render, render+detect (arm 320x240, ptz 780x480)
    python bench/sim.py --rigs ptz --randomise people,cutout=0   # the same for a randomised scene (one draw)
    python bench/sim.py --coverage      # per rig and person: % grid poses with a detection / a success
    python bench/sim.py --arm-visibility  # IK residual over the arm grid; poses where the arm enters its view
    python bench/sim.py --detector-options  # detect cost under other DetectorConfig values (for the 60 fps goal)

Coverage is exact over the full grid except for poses whose face centre projects more than one face-width
outside the frame: those are checked at 1 in --fp-stride and reported as false-positive counts (a face
the camera cannot see can only be detected falsely).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import sys
import time
from collections import deque

import cv2
import numpy as np
from tqdm import tqdm

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from facefind_common.core.mdp import MAX_STEPS, DetectorConfig, FaceDetector, is_success  # noqa: E402
from facefind_common.sim import ArmRig, ArmRigConfig, make_rig  # noqa: E402


def single_core() -> None:
    cv2.setNumThreads(1)  # per-core figures; pybullet's TinyRenderer is single-threaded anyway


# ---------------------------------------------------------------------------------------------------------
# Speed


def speed(rig_name: str, frames: int, person: int, randomise: str | None = None) -> None:
    from facefind_common.sim.randomise import Randomisation, apply_image, scene_draw

    cfg = Randomisation.parse(randomise)
    draw = scene_draw(cfg, np.random.default_rng([0, person, 0]), np.random.default_rng([0, person])) \
        if cfg.active else None
    rig = make_rig(rig_name, person, draw=draw if draw is not None and cfg.changes_scene else None)
    det = FaceDetector()
    rng = np.random.default_rng(0)
    poses = [rig.grid.pose(tuple(int(rng.integers(n)) for n in rig.grid.shape)) for _ in range(frames)]
    line = (f"{rig_name} {rig.width}x{rig.height} person {person}{', --randomise ' + randomise if draw else ''}, "
            f"{frames} uniform grid poses:")
    if rig_name == "arm":
        t = time.perf_counter()
        for pose in poses:
            rig.pose_error(pose)  # first visit solves IK; later ones hit the cache
        line += f" IK (first visit) {1e3 * (time.perf_counter() - t) / frames:.2f} ms/pose;"
    views = [rig.view(pose) for pose in poses]
    rig.render(poses[0])  # warm up
    t_render, t_detect, t_paint, t_parts = [], [], [], []
    cpu_render = cpu_detect = 0.0
    for pose, (eye, fw, up) in zip(poses, views, strict=True):
        c0 = time.process_time()
        t = time.perf_counter()
        frame = rig.render(pose)
        rgb = frame.rgb if draw is None else apply_image(frame.rgb, draw, rng)  # the camera's side counts as render
        t_render.append(time.perf_counter() - t)
        c1 = time.process_time()
        t = time.perf_counter()
        det.detect(rgb)
        t_detect.append(time.perf_counter() - t)
        cpu_render += c1 - c0
        cpu_detect += time.process_time() - c1
        # Pieces of render(), timed again on their own.
        seg = rig.scene.last_segmentation
        buf = frame.rgb.copy()
        t = time.perf_counter()
        rig.scene.backdrop.paint(buf, seg < 0, eye, fw, up)
        t_paint.append(time.perf_counter() - t)
        t = time.perf_counter()
        rig.scene.parts_mask(seg)
        t_parts.append(time.perf_counter() - t)
    r, d = np.mean(t_render), np.mean(t_detect)
    # CPU time counts only while this process runs, so it holds on a machine shared with other jobs.
    cr, cd = cpu_render / frames, cpu_detect / frames
    print(f"{line}\n  render {1e3 * r:.2f} ms ({1 / r:.0f} frames/s) = getCameraImage ~"
          f"{1e3 * (r - np.mean(t_paint) - np.mean(t_parts)):.2f} + room backdrop {1e3 * np.mean(t_paint):.2f}"
          f" + parts mask {1e3 * np.mean(t_parts):.2f} ms\n"
          f"  detect {1e3 * d:.2f} ms (median {1e3 * np.median(t_detect):.2f}, max {1e3 * np.max(t_detect):.1f})\n"
          f"  render+detect {1e3 * (r + d):.2f} ms = {1 / (r + d):.1f} frames/s per core (wall clock);"
          f" scene {rig.scene.triangles} person triangles\n"
          f"  CPU time per frame: render {1e3 * cr:.2f} ms, detect {1e3 * cd:.2f} ms: render {1 / cr:.0f}"
          f" frames/s, render+detect {1 / (cr + cd):.1f} frames/s per CPU-second"
          f" (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    rig.close()


# ---------------------------------------------------------------------------------------------------------
# Coverage


def ideal_view(rig, pose: dict[str, float]):
    """Camera (eye, forward, up) for a pose without IK (the arm's residual is < 1 mm, < 0.1 deg)."""
    if rig.name == "arm":
        th = pose["theta"]
        return (np.array([0.0, pose["y"], pose["z"]]), np.array([math.cos(th), 0.0, math.sin(th)]),
                np.array([-math.sin(th), 0.0, math.cos(th)]))
    return rig.view(pose)


def face_in_view(rig, pose: dict[str, float]) -> bool:
    eye, fw, up = ideal_view(rig, pose)
    d = rig.scene.face_centre - eye
    zc = float(d @ fw)
    if zc <= 0.05:
        return False
    cam = rig.scene.camera
    f = cam.focal_px
    margin = f * rig.config.face_size / zc  # one face width
    u = f * float(d @ np.cross(fw, up)) / zc
    v = f * float(d @ up) / zc
    return abs(u) < cam.width / 2 + margin and abs(v) < cam.height / 2 + margin


def reach_within(grid, success: np.ndarray, steps: int) -> np.ndarray:
    """Per pose: can some sequence of <= steps actions reach a success pose (breadth-first, backwards)?"""
    table = grid.neighbour_table(grid.action_steps())
    dist = np.full(grid.size, -1, np.int64)
    dist[success] = 0
    frontier = deque(np.flatnonzero(success).tolist())
    # Reverse edges: who leads to whom.
    rev: list[list[int]] = [[] for _ in range(grid.size)]
    for s, row in enumerate(table):
        for n in row:
            if n >= 0:
                rev[n].append(s)
    while frontier:
        n = frontier.popleft()
        if dist[n] >= steps:
            continue
        for s in rev[n]:
            if dist[s] < 0:
                dist[s] = dist[n] + 1
                frontier.append(s)
    return dist >= 0


def coverage_task(args: tuple[str, int, int, int, tuple[int, ...] | None]) -> dict:
    rig_name, person, variant, fp_stride, arm_z = args
    single_core()
    det = FaceDetector()
    rig = make_rig(rig_name, person, variant)
    grid = rig.grid
    detected = np.zeros(grid.size, bool)
    success = np.zeros(grid.size, bool)
    sizes = []
    fp_checked = fp_found = evaluated = 0
    for flat in range(grid.size):
        index = grid.unflat(flat)
        if rig_name == "arm" and arm_z is not None and index[1] not in arm_z:
            continue
        pose = grid.pose(index)
        visible = face_in_view(rig, pose)
        if not visible and flat % fp_stride:
            continue
        d = det.detect(rig.render(pose).rgb)
        if visible:
            evaluated += 1
            detected[flat] = d is not None
            success[flat] = d is not None and is_success(d.ratio)
            if d is not None:
                sizes.append(d.box[2])
        else:
            fp_checked += 1
            fp_found += d is not None
    reach = reach_within(grid, success, MAX_STEPS)
    if rig_name == "arm" and arm_z is not None:  # fractions over the subsampled z levels only
        keep = np.isin(np.array([grid.unflat(f)[1] for f in range(grid.size)]), arm_z)
        detected, success, reach = detected[keep], success[keep], reach[keep]
    parity = ""
    if rig_name == "arm":
        idx = np.array([grid.unflat(f) for f in np.flatnonzero(success)]).reshape(-1, 3)
        parity = f"{len({(i % 2, k % 2) for i, _, k in idx})}/4"
    rig.close()
    return {"rig": rig_name, "person": person, "variant": variant, "size": len(detected), "evaluated": evaluated,
            "det": detected.mean(), "succ": success.mean(), "n_succ": int(success.sum()), "reach": reach.mean(),
            "parity": parity, "fp": f"{fp_found}/{fp_checked}",
            "px": f"{np.median(sizes):.0f}" if sizes else "-"}


HEAD = (f"{'rig':4} {'person':>6} {'var':>3} {'poses':>6} {'face in view':>12} {'detected %':>10} "
        f"{'success %':>9} {'n succ':>6} {'reach<=20 %':>11} {'parity':>6} {'false pos':>9} {'face px':>7}")


def row_text(r: dict) -> str:
    return (f"{r['rig']:4} {r['person']:6d} {r['variant']:3d} {r['size']:6d} {r['evaluated']:12d} "
            f"{100 * r['det']:10.2f} {100 * r['succ']:9.2f} {r['n_succ']:6d} {100 * r['reach']:11.1f} "
            f"{r['parity']:>6} {r['fp']:>9} {r['px']:>7}")


def coverage(rigs: list[str], persons: list[int], variants: list[int], workers: int, fp_stride: int,
             arm_z: tuple[int, ...] | None) -> None:
    tasks = [(r, p, v, fp_stride, arm_z) for r in rigs for p in persons for v in variants]
    ctx = mp.get_context("spawn")
    rows = []
    with ctx.Pool(workers) as pool:
        bar = tqdm(pool.imap_unordered(coverage_task, tasks), total=len(tasks), desc="coverage")
        for r in bar:
            rows.append(r)
            bar.write(row_text(r))  # as they come, so an interrupted run still shows its rows
    rows.sort(key=lambda r: (r["rig"], r["person"], r["variant"]))
    if arm_z is not None and "arm" in rigs:
        print(f"arm subsample: z indices {list(arm_z)} (z = {[round(0.1 + 0.05 * i, 2) for i in arm_z]} m), "
              "all y and theta; reach counts paths through the full grid")
    print(HEAD)
    for r in rows:
        print(row_text(r))
    for rig in rigs:
        sel = [r for r in rows if r["rig"] == rig]
        if sel:
            print(f"{rig}: mean detected {100 * np.mean([r['det'] for r in sel]):.2f} %, success "
                  f"{100 * np.mean([r['succ'] for r in sel]):.2f} %, min success poses "
                  f"{min(r['n_succ'] for r in sel)}, min reach {100 * min(r['reach'] for r in sel):.1f} %")


# ---------------------------------------------------------------------------------------------------------
# Arm visibility


def arm_visibility(stride: int) -> None:
    """IK residual over the full arm grid, then how much of the arm (meshes loaded) each pose's camera sees."""
    single_core()
    rig = ArmRig(0, 0, ArmRigConfig(arm_visuals=True))
    grid = rig.grid
    t = time.perf_counter()
    res = np.array([rig.pose_error(grid.pose(grid.unflat(f))) for f in tqdm(range(grid.size), desc="IK")])
    print(f"IK over the full grid ({grid.size} poses, {1e3 * (time.perf_counter() - t) / grid.size:.2f} ms/pose): "
          f"position max {1e3 * res[:, 0].max():.4f} mm, mean {1e3 * res[:, 0].mean():.5f} mm; orientation max "
          f"{np.degrees(res[:, 1].max()):.4f} deg, mean {np.degrees(res[:, 1].mean()):.6f} deg")
    seen = []
    checked = range(0, grid.size, stride)
    for flat in tqdm(checked, desc="arm visibility"):
        pose = grid.pose(grid.unflat(flat))
        rig.render(pose)
        n = int((rig.scene.last_segmentation == rig.arm.body).sum())
        if n:
            seen.append((pose, n))
    print(f"arm (meshes loaded) visible in {len(seen)} of {len(checked)} poses (every {stride}th grid pose)")
    for pose, n in seen[:40]:
        print(f"  y={pose['y']:+.2f} z={pose['z']:.2f} theta={math.degrees(pose['theta']):+.1f} deg: {n} px")
    rig.close()


def detector_options(frames: int) -> None:
    """Detect time on uniform grid poses, and agreement with the default config near the face pose."""
    single_core()
    options = {"default": DetectorConfig(), "scale_factor 1.2": DetectorConfig(scale_factor=1.2),
               "min_size 28": DetectorConfig(min_size=(28, 28)),
               "scale 1.2 + min 28": DetectorConfig(scale_factor=1.2, min_size=(28, 28))}
    for rig_name in ("arm", "ptz"):
        rig = make_rig(rig_name, 1)
        rng = np.random.default_rng(0)
        poses = [rig.grid.pose(tuple(int(rng.integers(n)) for n in rig.grid.shape)) for _ in range(frames)]
        centre = [round((rig.face_pose()[a.name] - a.start) / a.step) for a in rig.grid.axes]
        near = [rig.grid.pose(tuple(int(np.clip(c + rng.integers(-2, 3), 0, a.count - 1))
                                    for c, a in zip(centre, rig.grid.axes, strict=True))) for _ in range(40)]
        uniform = [rig.render(q).rgb for q in poses]
        close = [rig.render(q).rgb for q in near]

        def outcome(d):
            return None if d is None else is_success(d.ratio)

        reference = [outcome(FaceDetector().detect(f)) for f in close]
        for name, cfg in options.items():
            det = FaceDetector(cfg)
            t = time.process_time()
            for f in uniform:
                det.detect(f)
            ms = 1e3 * (time.process_time() - t) / len(uniform)
            agree = sum(outcome(det.detect(f)) == r for f, r in zip(close, reference, strict=True))
            print(f"{rig_name} {name:20s} detect {ms:6.2f} ms CPU/frame; same outcome (none / detected / success)"
                  f" as default on {agree}/{len(close)} poses near the face")
        rig.close()


def _ints(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b) + 1) if b else [int(a)])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--coverage", action="store_true")
    ap.add_argument("--arm-visibility", action="store_true")
    ap.add_argument("--detector-options", action="store_true")
    ap.add_argument("--rigs", default="arm,ptz")
    ap.add_argument("--persons", default="0-23", help="e.g. 0-23 or 0,5,9")
    ap.add_argument("--variants", default="0", help="e.g. 0,1")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 0))
    ap.add_argument("--fp-stride", type=int, default=8)
    ap.add_argument("--arm-z", default="all", help="arm coverage: z indices to evaluate, e.g. 0,2,4 (default all)")
    ap.add_argument("--stride", type=int, default=1, help="arm visibility: every n-th grid pose")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--randomise", default=None, help="speed: one draw of facefind_common/sim/randomise.py")
    args = ap.parse_args()
    rigs = args.rigs.split(",")
    if args.coverage:
        arm_z = None if args.arm_z == "all" else tuple(_ints(args.arm_z))
        coverage(rigs, _ints(args.persons), _ints(args.variants), args.workers, args.fp_stride, arm_z)
    elif args.arm_visibility:
        arm_visibility(args.stride)
    elif args.detector_options:
        detector_options(args.frames)
    else:
        single_core()
        for rig in rigs:
            speed(rig, args.frames, person=1, randomise=args.randomise)


if __name__ == "__main__":
    main()
