"""What each live-sim randomisation flag does, on its own: over a few draws, how far the 84x84 state moves
from the clean one and whether the detector still finds (and centres) the face at the face pose.

    python -m facefind_common.sim.randomise_probe --rig ptz --person 20 --draws 8

A flag the detector cannot survive at the face pose would teach a live-sim policy that centred faces are
not there; this is the check to run before turning one on.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from facefind_common.core.mdp import TAU, FaceDetector, to_state
from facefind_common.sim import make_rig
from facefind_common.sim.randomise import Randomisation, apply_image, scene_draw

# One setting per flag, about as strong as the training would use.
FLAGS: dict[str, Randomisation] = {
    "none": Randomisation(),
    "light_deg=30": Randomisation(light_deg=30),
    "light_gain=0.3": Randomisation(light_gain=0.3),
    "exposure=0.7": Randomisation(exposure=0.7),
    "gamma=0.3": Randomisation(gamma=0.3),
    "wall_colour=0.2": Randomisation(wall_colour=0.2),
    "floor_colour=0.2": Randomisation(floor_colour=0.2),
    "noise_std=6": Randomisation(noise_std=6),
    "blur_sigma=1.5": Randomisation(blur_sigma=1.5),
    "jpeg_quality=20-60": Randomisation(jpeg_quality=(20, 60)),
    "camera_height=0.1": Randomisation(camera_height=0.1),
    "pose_jitter=0.1": Randomisation(pose_jitter=0.1),
}


def probe(rig_name: str, person: int, variant: int, draws: int, seed: int = 0) -> list[dict]:
    det = FaceDetector()
    clean_rig = make_rig(rig_name, person, variant)
    pose = clean_rig.face_pose()
    clean = to_state(clean_rig.render(pose).rgb).astype(np.float32)
    clean_rig.close()
    rows = []
    for name, cfg in FLAGS.items():
        rng = np.random.default_rng(seed)
        found = centred = 0
        delta = []
        for _ in range(draws):
            d = scene_draw(cfg, rng)
            rig = make_rig(rig_name, person, variant, draw=d if cfg.changes_scene else None)
            try:
                rgb = apply_image(rig.render(pose).rgb, d, rng)
            finally:
                rig.close()
            hit = det.detect(rgb)
            found += hit is not None
            centred += hit is not None and hit.ratio <= TAU
            delta.append(float(np.abs(to_state(rgb).astype(np.float32) - clean).mean()))
        rows.append({"flag": name, "draws": draws, "detected": found / draws, "centred": centred / draws,
                     "state_change": float(np.mean(delta))})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m facefind_common.sim.randomise_probe",
                                description=__doc__.splitlines()[0])
    p.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    p.add_argument("--person", type=int, default=20)
    p.add_argument("--variant", type=int, default=0)
    p.add_argument("--draws", type=int, default=8)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    rows = probe(args.rig, args.person, args.variant, args.draws)
    print("| flag | draws | face detected | face centred (ratio <= tau) | mean abs state change (grey levels) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['flag']} | {r['draws']} | {r['detected']:.2f} | {r['centred']:.2f} | {r['state_change']:.1f} |")
    print(f"({time.perf_counter() - t0:.0f} s; {args.rig} person {args.person} variant {args.variant}, face pose)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
