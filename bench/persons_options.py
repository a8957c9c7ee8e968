"""Each lifelike option on its own (on top of body=1): at each draw's face pose, how often the face is detected
and centred; at body=1's face pose, how far the 84x84 state moves from the plain lifelike scene's.

    .venv/bin/python bench/persons_options.py 3,5,8,11,12,14     # person ids (ptz, variant 0, seed 0)
"""
import sys
import time

import numpy as np

from facefind_common.core.mdp import TAU, FaceDetector, to_state
from facefind_common.sim import make_rig
from facefind_common.sim.randomise import Randomisation, apply_image, scene_draw

OPTIONS = ["body=1", "body=1,skin=1", "body=1,hair=1", "body=1,clothing=1", "body=1,poses=1", "body=1,cutout=1",
           "body=1,room_photos=1", "body=1,props=4", "body=1,occlusion=1", "body=1,distractors=2",
           "body=1,light_colour=0.15", "body=1,auto_exposure=0.7", "people,cutout=0", "people"]
persons = [int(x) for x in (sys.argv[1] if len(sys.argv) > 1 else "3,5,8,11").split(",")]
det = FaceDetector()
t0 = time.time()
print("| randomise | scenes | face detected | face centred (ratio <= tau) | mean abs state change vs body=1 |")
print("|---|---|---|---|---|")
base = {}
for text in OPTIONS:
    cfg = Randomisation.parse(text)
    found = centred = 0
    delta = []
    for person in persons:
        d = scene_draw(cfg, np.random.default_rng([0, person, 0]), np.random.default_rng([0, person]))
        rig = make_rig("ptz", person, 0, draw=d)
        own = rig.face_pose()  # where this draw puts the face (sitting, a cut-out: lower)
        hit = det.detect(apply_image(rig.render(own).rgb, d, np.random.default_rng([0, person])))
        pose = own if text == "body=1" else base[person][1]
        rgb = apply_image(rig.render(pose).rgb, d, np.random.default_rng([0, person]))
        rig.close()
        found += hit is not None
        centred += hit is not None and hit.ratio <= TAU
        state = to_state(rgb).astype(np.float32)
        if text == "body=1":
            base[person] = (state, pose)
        delta.append(float(np.abs(state - base[person][0]).mean()))
    n = len(persons)
    print(f"| {text} | {n} | {found / n:.2f} | {centred / n:.2f} | {np.mean(delta):.1f} |", flush=True)
print(f"({time.time() - t0:.0f} s; persons {persons}, variant 0, seed 0)")
