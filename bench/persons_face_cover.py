"""Per scene of a capture setting: success poses among the face pose's 5x5 neighbourhood (image parts on).

    .venv/bin/python bench/persons_face_cover.py people,cutout=0 3,4,5,6,7,8,9,10,11,12,13,14
"""
import sys
import time

import numpy as np

from facefind_common.core.mdp import FaceDetector, is_success
from facefind_common.sim import make_rig
from facefind_common.sim.randomise import Randomisation, apply_image, scene_draw

cfg = Randomisation.parse(sys.argv[1])
persons = [int(x) for x in sys.argv[2].split(",")]
variants = [int(x) for x in (sys.argv[3] if len(sys.argv) > 3 else "0,1").split(",")]
seed = int(sys.argv[4]) if len(sys.argv) > 4 else 0
det = FaceDetector()
t0 = time.time()
rows = []
for person in persons:
    for v in variants:
        d = scene_draw(cfg, np.random.default_rng([seed, person, v]), np.random.default_rng([seed, person]))
        rig = make_rig("ptz", person, v, draw=d)
        g = rig.grid
        c = [round((rig.face_pose()[a.name] - a.start) / a.step) for a in g.axes]
        succ = 0
        for di in range(-2, 3):
            for dj in range(-2, 3):
                idx = (min(max(c[0] + di, 0), g.shape[0] - 1), min(max(c[1] + dj, 0), g.shape[1] - 1))
                rng = np.random.default_rng([seed, person, v, di + 5, dj + 5])
                f = apply_image(rig.render(g.pose(idx)).rgb, d, rng)
                h = det.detect(f)
                succ += h is not None and is_success(h.ratio)
        rig.close()
        what = d.look["pose"] if d.look else ("cut-out" if d.cutout else "box")
        rows.append(succ)
        print(f"person {person} v{v} ({what}): {succ}/25 success poses near the face", flush=True)
print(f"{sys.argv[1]}: scenes with none: {sum(r == 0 for r in rows)}/{len(rows)}, mean {np.mean(rows):.1f}/25 "
      f"({time.time() - t0:.0f} s)")
