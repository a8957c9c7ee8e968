"""Pose grids: the discretised workspace of a rig, and Table 1's actions as whole grid steps.

Both envs (live sim and replay) move on the same grid, so a live episode and a replay episode from the
same pose visit the same poses. The arm grid is exactly the paper's (21 x 5 x 65); the PTZ grid is
26 pan x 46 tilt at pi/75 by default, or the paper's fine tilt step 13pi/8748 (244 positions) with the
actions snapped to the nearest whole number of steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from facefind_common.core.mdp import ACTIONS, Action


@dataclass(frozen=True)
class Axis:
    name: str
    start: float
    step: float
    count: int
    unit: str

    @property
    def values(self) -> np.ndarray:
        return self.start + self.step * np.arange(self.count)

    @property
    def stop(self) -> float:
        return self.start + self.step * (self.count - 1)


class SnapError(ValueError):
    pass


@dataclass(frozen=True)
class PoseGrid:
    rig: str
    axes: tuple[Axis, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(a.count for a in self.axes)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    def pose(self, index: tuple[int, ...]) -> dict[str, float]:
        return {a.name: float(a.start + a.step * i) for a, i in zip(self.axes, index, strict=True)}

    def flat(self, index: tuple[int, ...]) -> int:
        return int(np.ravel_multi_index(index, self.shape))

    def unflat(self, flat: int) -> tuple[int, ...]:
        return tuple(int(i) for i in np.unravel_index(flat, self.shape))

    def action_steps(self, actions: tuple[Action, ...] | None = None, max_snap: float = 0.05) -> np.ndarray:
        """(8, n_axes) int array: each action as whole grid steps per axis.

        An action whose physical delta is not within `max_snap` (relative) of a whole number of steps is
        refused: the replay env would otherwise silently teach a different MDP.
        """
        actions = actions or ACTIONS[self.rig]
        steps = np.zeros((len(actions), len(self.axes)), dtype=np.int64)
        for i, act in enumerate(actions):
            k = self.axis_names.index(act.axis)
            exact = act.delta / self.axes[k].step
            snapped = round(exact)
            if snapped == 0 or abs(exact - snapped) > max_snap * abs(exact):
                raise SnapError(
                    f"action {act.number} ({act.label}) is {exact:.3f} steps of axis {act.axis!r} "
                    f"(step {self.axes[k].step:.6g}); it does not fit whole grid steps"
                )
            steps[i, k] = snapped
        return steps

    def neighbour_table(self, steps: np.ndarray) -> np.ndarray:
        """(size, 8) int32 of flat next-pose indices, -1 where the action leaves the range."""
        idx = np.indices(self.shape).reshape(len(self.shape), -1).T  # (size, n_axes)
        table = np.empty((self.size, steps.shape[0]), dtype=np.int32)
        upper = np.array(self.shape)
        for a in range(steps.shape[0]):
            nxt = idx + steps[a]
            ok = np.all((nxt >= 0) & (nxt < upper), axis=1)
            flat = np.ravel_multi_index(np.clip(nxt, 0, upper - 1).T, self.shape)
            table[:, a] = np.where(ok, flat, -1)
        return table

    def to_dict(self) -> dict:
        return {"rig": self.rig, "axes": [a.__dict__ for a in self.axes]}

    @staticmethod
    def from_dict(d: dict) -> PoseGrid:
        return PoseGrid(d["rig"], tuple(Axis(**a) for a in d["axes"]))


def arm_grid() -> PoseGrid:
    """Section 4.1: y in [-0.5, 0.5] step 0.05, z in [0.1, 0.3] step 0.05, theta in [-pi/2, pi/2] step pi/64."""
    return PoseGrid("arm", (
        Axis("y", -0.5, 0.05, 21, "m"),
        Axis("z", 0.1, 0.05, 5, "m"),
        Axis("theta", -math.pi / 2, math.pi / 64, 65, "rad"),
    ))


PTZ_PAN_RANGE = (-math.pi / 6, math.pi / 6)
PTZ_TILT_RANGE = (-math.pi / 6, 7 * math.pi / 16)


def ptz_grid(fine_tilt: bool = False) -> PoseGrid:
    """Section 4.2: pan [-pi/6, pi/6] at pi/75 (26); tilt [-pi/6, 7pi/16] at pi/75 (46) or 13pi/8748 (244)."""
    tilt_step = 13 * math.pi / 8748 if fine_tilt else math.pi / 75
    tilt_count = int(math.floor((PTZ_TILT_RANGE[1] - PTZ_TILT_RANGE[0]) / tilt_step + 1e-9)) + 1
    return PoseGrid("ptz", (
        Axis("pan", PTZ_PAN_RANGE[0], math.pi / 75, 26, "rad"),
        Axis("tilt", PTZ_TILT_RANGE[0], tilt_step, tilt_count, "rad"),
    ))


def grid_for(rig: str, fine_tilt: bool = False) -> PoseGrid:
    if rig == "arm":
        return arm_grid()
    if rig == "ptz":
        return ptz_grid(fine_tilt)
    raise ValueError(f"unknown rig {rig!r} (expected 'arm' or 'ptz')")
