"""False faces in photo rooms: Haar detections on frames whose centre is away from the person's face.

    .venv/bin/python bench/persons_false_faces.py body=1,room_photos=1 12 30   # randomise, seeds, views
"""
import sys
import time

import cv2
import numpy as np

from facefind_common.core.mdp import FaceDetector
from facefind_common.sim import make_rig
from facefind_common.sim.randomise import Randomisation, apply_image, scene_draw

cv2.setNumThreads(1)
cfg = Randomisation.parse(sys.argv[1] if len(sys.argv) > 1 else "body=1,room_photos=1")
seeds = int(sys.argv[2]) if len(sys.argv) > 2 else 10
poses = int(sys.argv[3]) if len(sys.argv) > 3 else 30
det = FaceDetector()
fp = n = 0
t_det = 0.0
for s in range(seeds):
    person = 3 + s % 12
    rng = np.random.default_rng([s, person, 0])
    d = scene_draw(cfg, rng, np.random.default_rng([s, person]))
    rig = make_rig("ptz", person, 0, draw=d)
    face = rig.face_pose()
    prng = np.random.default_rng(s)
    g = rig.grid
    for _ in range(poses):
        pose = g.pose(tuple(int(prng.integers(k)) for k in g.shape))
        far = abs(pose["pan"] - face["pan"]) > 0.45 or abs(pose["tilt"] - face["tilt"]) > 0.35
        if not far:
            continue
        rgb = apply_image(rig.render(pose).rgb, d, prng)
        t = time.process_time()
        hit = det.detect(rgb)
        t_det += time.process_time() - t
        n += 1
        if hit is not None:
            fp += 1
            cv2.imwrite(f"/tmp/fp-{s}-{fp}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    rig.close()
print(f"{sys.argv[1] if len(sys.argv) > 1 else ''}: false faces on {fp} of {n} frames away from the face; "
      f"detect {1e3 * t_det / max(n, 1):.1f} ms CPU/frame")
