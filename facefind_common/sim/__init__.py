"""Simulated rigs (paper sections 2 and 4): pybullet renders of a person seen by an arm camera or a PTZ camera.

    rig = make_rig("arm", person=3)          # or "ptz"; variant=0/1 = the two captures per person
    frame = rig.render({"y": 0.0, "z": 0.2, "theta": 0.5})
    frame.rgb, frame.parts                   # (H, W, 3) uint8, bitmask over PARTS
"""

from facefind_common.sim.persons import N_PERSONS, PARTS, person_spec
from facefind_common.sim.rigs import ArmRig, ArmRigConfig, PtzRig, PtzRigConfig, make_rig
from facefind_common.sim.scene import RenderedFrame

# Part of every capture's parameter hash: bump it whenever a change would alter rendered frames, so old
# captures are re-rendered instead of re-used.
SCENE_VERSION = 1

__all__ = ["SCENE_VERSION", "N_PERSONS", "PARTS", "ArmRig", "ArmRigConfig", "PtzRig", "PtzRigConfig", "RenderedFrame",
           "make_rig", "person_spec"]
