import math

import numpy as np
import pytest

from facefind_common.core import mdp
from facefind_common.core.grid import SnapError, arm_grid, ptz_grid


def test_reward_at_tau_exactly_just_above_and_out_of_range():
    assert mdp.reward(mdp.TAU, out_of_range=False) == 1.0
    assert mdp.reward(float(np.nextafter(mdp.TAU, 1.0)), out_of_range=False) == -0.05
    assert mdp.reward(None, out_of_range=False) == -0.05  # no face detected
    assert mdp.reward(0.0, out_of_range=True) == -1.0  # out of range wins over a centred face


def test_centring_ratio_is_distance_over_height_plus_width():
    # 320x240 frame, a 40x40 face whose centre is 30 px right and 40 px below the image centre: D = 50.
    assert mdp.centring_ratio((160 + 30 - 20, 120 + 40 - 20, 40, 40), 320, 240) == pytest.approx(50 / 560)
    assert mdp.centring_ratio((140, 100, 40, 40), 320, 240) == 0.0


def test_arm_action_table_is_table_1_simulated_column():
    got = [(a.number, a.axis, a.delta) for a in mdp.ARM_ACTIONS]
    assert got == [(1, "y", 0.1), (2, "y", -0.1), (3, "z", 0.05), (4, "z", -0.05),
                   (5, "theta", math.pi / 32), (6, "theta", math.pi / 8),
                   (7, "theta", -math.pi / 32), (8, "theta", -math.pi / 8)]


def test_ptz_action_table_with_row_5_to_8_correction():
    got = [(a.number, a.axis, a.delta) for a in mdp.PTZ_ACTIONS]
    u = math.pi / 75
    assert got == [(1, "tilt", -4 * u), (2, "tilt", -u), (3, "tilt", u), (4, "tilt", 4 * u),
                   (5, "pan", -4 * u), (6, "pan", -u), (7, "pan", u), (8, "pan", 4 * u)]
    # The correction makes the pan column symmetric, like the tilt column.
    pans = sorted(a.delta for a in mdp.PTZ_ACTIONS if a.axis == "pan")
    assert pans == pytest.approx([-p for p in reversed(pans)])


def test_grid_shapes_are_the_papers():
    assert arm_grid().shape == (21, 5, 65) and arm_grid().size == 6825
    assert ptz_grid().shape == (26, 46)
    g = ptz_grid(fine_tilt=True)
    assert g.axes[1].step == pytest.approx(13 * math.pi / 8748)
    assert g.axes[1].stop <= 7 * math.pi / 16 + 1e-9


def test_grid_index_deltas():
    assert arm_grid().action_steps().tolist() == [
        [2, 0, 0], [-2, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 2], [0, 0, 8], [0, 0, -2], [0, 0, -8]]
    assert ptz_grid().action_steps().tolist() == [
        [0, -4], [0, -1], [0, 1], [0, 4], [-4, 0], [-1, 0], [1, 0], [4, 0]]
    # The fine tilt step snaps pi/75 to 9 steps and 4pi/75 to 36.
    assert ptz_grid(fine_tilt=True).action_steps()[:4, 1].tolist() == [-36, -9, 9, 36]


def test_neighbour_table_marks_out_of_range():
    g = arm_grid()
    t = g.neighbour_table(g.action_steps())
    corner = g.flat((0, 0, 0))
    assert t[corner, 1] == -1 and t[corner, 3] == -1 and t[corner, 6] == -1 and t[corner, 7] == -1
    assert g.unflat(int(t[corner, 0])) == (2, 0, 0)
    assert g.unflat(int(t[corner, 5])) == (0, 0, 8)
    top = g.flat((20, 4, 64))
    assert t[top, 0] == -1 and t[top, 2] == -1 and t[top, 4] == -1


def test_a_grid_whose_step_does_not_fit_the_actions_is_refused():
    from facefind_common.core.grid import Axis, PoseGrid

    g = PoseGrid("arm", (Axis("y", 0, 0.03, 5, "m"), Axis("z", 0, 0.05, 3, "m"), Axis("theta", 0, 0.05, 5, "rad")))
    with pytest.raises(SnapError, match="does not fit whole grid steps"):
        g.action_steps()


def test_state_is_84x84_uint8_grayscale():
    rgb = np.zeros((240, 320, 3), np.uint8)
    rgb[:, :160, 0] = 255
    s = mdp.to_state(rgb)
    assert s.shape == (84, 84) and s.dtype == np.uint8
    assert s[:, :40].mean() > 70 and s[:, 44:].max() == 0


def test_detector_picks_the_largest_face():
    import cv2
    from skimage import data

    faces = (data.lfw_subset()[:2] * 255).astype(np.uint8)
    canvas = np.full((240, 320), 128, np.uint8)
    canvas[20:60, 20:60] = cv2.resize(faces[0], (40, 40), interpolation=cv2.INTER_CUBIC)
    canvas[100:196, 180:276] = cv2.resize(faces[1], (96, 96), interpolation=cv2.INTER_CUBIC)
    det = mdp.FaceDetector().detect(np.stack([canvas] * 3, axis=2))
    assert det is not None
    x, y, w, h = det.box
    assert w > 60 and 150 < x + w / 2 < 300
    assert det.ratio == pytest.approx(mdp.centring_ratio(det.box, 320, 240))
    assert mdp.FaceDetector().detect(np.full((240, 320, 3), 128, np.uint8)) is None
