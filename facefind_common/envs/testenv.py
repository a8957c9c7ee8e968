"""A tiny image env for tests: a 1-D corridor drawn as 84x84 frames, with the real envs' contract.

The agent stands in one of `n_cells` cells; the frame shows a bright bar over its cell and a grey mark over
the goal cell. The 8 actions mirror Table 1's structure in one dimension: pairs of +/- moves of different
sizes (+1, -1, +2, -2, then fine/coarse +1, +4, -1, -4), so the big moves leave the range near the ends.
Rewards follow section 2.2: +1 on reaching the goal, -1 out of range (the agent stays; both terminate),
-0.05 otherwise; truncation (not termination) after `max_steps` steps.
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np

from facefind_common.core.mdp import MAX_STEPS, N_ACTIONS, REWARD_OUT_OF_RANGE, REWARD_STEP, REWARD_SUCCESS, STATE_SIZE

ENV_ID = "facefind/Corridor-v0"
DELTAS = (+1, -1, +2, -2, +1, +4, -1, -4)
BACKGROUND, GOAL_MARK, AGENT = 30, 120, 255


class CorridorEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, n_cells: int = 10, goal: int = 6, max_steps: int = MAX_STEPS,
                 channel_first: bool = False, render_mode: str | None = None):
        if not 0 <= goal < n_cells or n_cells * 2 > STATE_SIZE:
            raise ValueError(f"need 0 <= goal < n_cells <= {STATE_SIZE // 2}, got goal={goal} n_cells={n_cells}")
        self.n_cells, self.goal, self.max_steps = n_cells, goal, max_steps
        self.channel_first = channel_first
        self.render_mode = render_mode
        shape = (1, STATE_SIZE, STATE_SIZE) if channel_first else (STATE_SIZE, STATE_SIZE, 1)
        self.observation_space = gym.spaces.Box(0, 255, shape, np.uint8)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        starts = np.array([c for c in range(n_cells) if c != goal])
        self._eval_starts = starts[1::3]  # held out: every third start
        self._train_starts = np.setdiff1d(starts, self._eval_starts)
        self._frames = np.stack([self._draw(c) for c in range(n_cells)])
        self.cell = self.steps = 0

    def _draw(self, cell: int) -> np.ndarray:
        width = STATE_SIZE // self.n_cells
        img = np.full((STATE_SIZE, STATE_SIZE), BACKGROUND, dtype=np.uint8)
        img[:12, self.goal * width:(self.goal + 1) * width] = GOAL_MARK
        img[20:, cell * width:(cell + 1) * width] = AGENT
        return img

    def _obs(self) -> np.ndarray:
        frame = self._frames[self.cell]
        return frame[None].copy() if self.channel_first else frame[:, :, None].copy()

    def start_ids(self, split: str = "train") -> np.ndarray:
        if split not in ("train", "eval"):
            raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
        return (self._train_starts if split == "train" else self._eval_starts).copy()

    def oracle_steps(self, start_id: int) -> int:
        """Fewest steps from cell start_id to the goal (BFS), -1 if unreachable."""
        dist = {int(start_id): 0}
        queue = deque([int(start_id)])
        while queue:
            c = queue.popleft()
            if c == self.goal:
                return dist[c]
            for d in DELTAS:
                n = c + d
                if 0 <= n < self.n_cells and n not in dist:
                    dist[n] = dist[c] + 1
                    queue.append(n)
        return -1

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("start")
        if start is None:
            start = int(self.np_random.choice(self._train_starts))
        elif not (0 <= int(start) < self.n_cells) or int(start) == self.goal:
            raise ValueError(f"start {start} is not a start id (0..{self.n_cells - 1}, not the goal)")
        self.cell, self.steps = int(start), 0
        return self._obs(), {"start": self.cell, "success": False}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} outside Discrete({N_ACTIONS})")
        self.steps += 1
        nxt = self.cell + DELTAS[int(action)]
        out_of_range = not 0 <= nxt < self.n_cells
        if not out_of_range:
            self.cell = nxt
        success = not out_of_range and self.cell == self.goal
        reward = REWARD_OUT_OF_RANGE if out_of_range else REWARD_SUCCESS if success else REWARD_STEP
        terminated = out_of_range or success
        truncated = not terminated and self.steps >= self.max_steps
        info = {"success": success, "out_of_range": out_of_range, "cell": self.cell}
        return self._obs(), float(reward), terminated, truncated, info

    def render(self):
        return np.repeat(self._frames[self.cell][:, :, None], 3, axis=2)


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=CorridorEnv)


register()
