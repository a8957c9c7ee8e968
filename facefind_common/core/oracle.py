"""The BFS oracle: the optimal number of steps from every pose to a success pose, the task's physical limit.

Distances are computed backwards from the success poses over the grid's neighbour table (an action that
leaves the range ends the episode, so it is no edge). The arm's y and theta actions move an even number of
grid steps, so the arm grid splits into parity classes; a pose whose class holds no success pose is
unreachable (distance -1), and the envs leave such poses out of their start sets.
"""

from __future__ import annotations

import numpy as np

UNREACHABLE = -1


def distances(table: np.ndarray, success: np.ndarray) -> np.ndarray:
    """(N,) int32 steps-to-success for one scene. table: (N, A) next index or -1; success: (N,) bool.

    A success pose itself has distance 0 (but is never a start). Vectorised Bellman iteration: each round
    extends the frontier by one step, so it runs (longest shortest path) rounds.
    """
    n = table.shape[0]
    big = np.iinfo(np.int32).max // 2
    dist = np.where(success, 0, big).astype(np.int32)
    valid = table >= 0
    safe = np.where(valid, table, 0)
    while True:
        via = np.where(valid, dist[safe], big).min(axis=1) + 1
        new = np.minimum(dist, via)
        if np.array_equal(new, dist):
            break
        dist = new
    dist[dist >= big] = UNREACHABLE
    assert dist.shape == (n,)
    return dist


def optimality_gap(policy_steps: np.ndarray, oracle_steps: np.ndarray) -> float:
    """Mean steps of a policy divided by the oracle's mean steps on the same starts (1.0 = optimal)."""
    policy_steps = np.asarray(policy_steps, float)
    oracle_steps = np.asarray(oracle_steps, float)
    if policy_steps.shape != oracle_steps.shape or policy_steps.size == 0:
        raise ValueError("optimality_gap needs the same non-empty set of starts for policy and oracle")
    if np.any(oracle_steps <= 0):
        raise ValueError("optimality_gap: starts must be reachable non-success poses (oracle steps >= 1)")
    return float(policy_steps.mean() / oracle_steps.mean())


def histogram(dist: np.ndarray) -> dict[int, int]:
    values, counts = np.unique(dist, return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}
