"""Replay memory: a ring of uint8 frames where each frame is stored once.

The unit of insertion is a Segment, one episode or a piece of one: frames (T+1, 84, 84) and per-step
actions, rewards, terminated, truncated (T,), step t going frames[t] -> frames[t+1]. A segment occupies
T+1 consecutive ring slots; slot i holds a frame and, unless it is a segment's last frame, the transition
that starts from it. The transition's bootstrap state lies `n` slots ahead in the same segment, so:

- memory is one frame per step plus one per segment (not two frames per transition);
- wrap-around is safe: slots are overwritten oldest first, and a transition's first slot is always older
  than its bootstrap slot, so a transition disappears before its bootstrap frame can be overwritten;
- n-step returns are computed once, at insertion: a window that reaches a termination stops there and does
  not bootstrap; one that reaches a truncation (or the end of a segment whose episode goes on) bootstraps
  from that last frame with gamma^k, k < n. Both are correct targets; pieces of one episode sent as
  separate segments only shorten the windows at the cut.

Sampling is uniform over stored transitions (paper section 3: "a uniform probability distribution over a
replay memory of m transitions") or, as an option, proportional to priority (Schaul et al. 2016, Ape-X).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facefind_common.core.mdp import N_ACTIONS, STATE_SIZE

FRAME_SHAPE = (STATE_SIZE, STATE_SIZE)


class SegmentError(ValueError):
    """A segment that cannot be stored (wrong shapes, dtypes, values). The message says which part."""


@dataclass
class Segment:
    frames: np.ndarray  # (T+1, 84, 84) uint8; (T+1, 84, 84, 1) and (T+1, 1, 84, 84) are accepted too
    actions: np.ndarray  # (T,) int
    rewards: np.ndarray  # (T,) float
    terminated: np.ndarray  # (T,) bool; only the last step may be True
    truncated: np.ndarray  # (T,) bool; only the last step may be True
    weights_version: np.ndarray | None = None  # (T,) int: version of the weights that chose each action
    priorities: np.ndarray | None = None  # (T,) raw |TD| from the actor; the buffer applies alpha

    def __len__(self) -> int:
        return len(self.actions)

    def checked(self, frame_shape: tuple[int, ...] = FRAME_SHAPE, n_actions: int = N_ACTIONS) -> Segment:
        """The same segment with canonical shapes and dtypes, or SegmentError saying what is wrong."""
        actions = np.asarray(self.actions)
        t = actions.shape[0] if actions.ndim == 1 else -1
        if t < 1:
            raise SegmentError(f"actions must be a non-empty 1-D array, got shape {actions.shape}")
        frames = np.asarray(self.frames)
        if frames.dtype != np.uint8:
            raise SegmentError(f"frames must be uint8, got {frames.dtype}")
        if frames.shape[0] != t + 1 or frames[0].size != int(np.prod(frame_shape)):
            raise SegmentError(f"frames must be ({t + 1}, {frame_shape}) for {t} steps, got {frames.shape}")
        frames = frames.reshape(t + 1, *frame_shape)
        if not np.issubdtype(actions.dtype, np.integer) or actions.min() < 0 or actions.max() >= n_actions:
            raise SegmentError(f"actions must be integers in [0, {n_actions}), got {actions.dtype} {actions}")
        rewards = _per_step(self.rewards, t, "rewards", np.float32)
        if not np.all(np.isfinite(rewards)):
            raise SegmentError("rewards must be finite")
        terminated = _per_step(self.terminated, t, "terminated", bool)
        truncated = _per_step(self.truncated, t, "truncated", bool)
        if terminated[:-1].any() or truncated[:-1].any():
            raise SegmentError("only a segment's last step may be terminated or truncated (an episode ended "
                               "inside the segment)")
        version = None if self.weights_version is None else _per_step(
            self.weights_version, t, "weights_version", np.int64)
        priorities = None
        if self.priorities is not None:
            priorities = _per_step(self.priorities, t, "priorities", np.float64)
            if not np.all(np.isfinite(priorities)) or priorities.min() < 0:
                raise SegmentError("priorities must be finite and >= 0")
        return Segment(frames, actions.astype(np.int64), rewards, terminated, truncated, version, priorities)


def _per_step(values, t: int, name: str, dtype) -> np.ndarray:
    arr = np.asarray(values)
    if arr.shape != (t,):
        raise SegmentError(f"{name} must have shape ({t},), got {arr.shape}")
    if dtype is bool and arr.dtype != bool and not np.all((arr == 0) | (arr == 1)):
        raise SegmentError(f"{name} must be booleans")
    return arr.astype(dtype, copy=False)


class SegmentBuilder:
    """Turns a stream of env steps into Segments: one per episode, cut every `max_len` steps.

    Used by the single-process loop, by ReplayBuffer.add and by actors that ship segments to a learner.
    A cut episode goes on in the next segment, which starts with the frame the previous one ended on.
    """

    def __init__(self, max_len: int = 64):
        if max_len < 1:
            raise ValueError("max_len must be >= 1")
        self.max_len = max_len
        self._frames: list[np.ndarray] = []
        self._steps: list[tuple] = []

    @property
    def last_frame(self) -> np.ndarray | None:
        return self._frames[-1] if self._frames else None

    def start(self, obs: np.ndarray) -> Segment | None:
        """Begin an episode at `obs`; returns what was pending from an unfinished one, if anything."""
        pending = self.flush()
        self._frames = [np.array(obs, dtype=np.uint8)]
        return pending

    def step(self, action: int, reward: float, next_obs: np.ndarray, terminated: bool, truncated: bool,
             weights_version: int = -1, priority: float | None = None) -> Segment | None:
        """Record one step; returns a Segment when the episode ends or the segment is full."""
        if not self._frames:
            raise RuntimeError("SegmentBuilder.step before start(obs)")
        self._frames.append(np.array(next_obs, dtype=np.uint8))
        self._steps.append((action, reward, terminated, truncated, weights_version, priority))
        if terminated or truncated:
            seg = self.flush()
            self._frames = []
            return seg
        if len(self._steps) >= self.max_len:
            return self.flush()
        return None

    def flush(self) -> Segment | None:
        """The pending steps as a Segment (None if there are none); the episode, if open, goes on."""
        if not self._steps:
            return None
        action, reward, term, trunc, version, prio = zip(*self._steps, strict=True)
        seg = Segment(
            frames=np.stack(self._frames), actions=np.array(action, dtype=np.int64),
            rewards=np.array(reward, dtype=np.float32), terminated=np.array(term, dtype=bool),
            truncated=np.array(trunc, dtype=bool), weights_version=np.array(version, dtype=np.int64),
            priorities=None if any(p is None for p in prio) else np.array(prio, dtype=np.float64),
        )
        self._frames = self._frames[-1:]
        self._steps = []
        return seg


@dataclass
class Batch:
    """A sample of transitions as numpy arrays (zero-copy into torch with torch.from_numpy)."""

    obs: np.ndarray  # (B, 84, 84) uint8
    actions: np.ndarray  # (B,) int64
    rewards: np.ndarray  # (B,) float32: n-step return sum_k gamma^k r_{t+k}
    next_obs: np.ndarray  # (B, 84, 84) uint8: the state n steps later (bootstrap state)
    terminated: np.ndarray  # (B,) bool: the window ends in a termination -> no bootstrap
    truncated: np.ndarray  # (B,) bool: the window ends in a truncation -> bootstrap (informational)
    n_steps: np.ndarray  # (B,) int64: window length n' <= n; the bootstrap discount is gamma^n'
    indices: np.ndarray  # (B,) int64: ring slots, for update_priorities
    stamps: np.ndarray  # (B,) int64: write stamps of those slots, so stale priority updates are dropped
    is_weights: np.ndarray  # (B,) float32: importance-sampling weights (ones when uniform)
    weights_version: np.ndarray  # (B,) int64: weights version that acted (-1 if unknown)

    def discount(self, gamma: float) -> np.ndarray:
        """gamma^n' * (1 - terminated): the factor in front of max_a' Q_target(s', a')."""
        return (gamma ** self.n_steps * ~self.terminated).astype(np.float32)


class SumTree:
    """Binary sum tree over `capacity` leaves; vectorised updates and prefix-sum searches, O(log n)."""

    def __init__(self, capacity: int):
        self.n_leaves = 1 << max(0, int(capacity - 1).bit_length())
        self.depth = self.n_leaves.bit_length() - 1
        self.nodes = np.zeros(2 * self.n_leaves, dtype=np.float64)  # node 1 is the root

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        return self.nodes[idx + self.n_leaves]

    def set(self, idx: np.ndarray, values: np.ndarray) -> None:
        pos = np.asarray(idx, dtype=np.int64) + self.n_leaves
        self.nodes[pos] = values
        for _ in range(self.depth):
            pos = np.unique(pos >> 1)
            self.nodes[pos] = self.nodes[2 * pos] + self.nodes[2 * pos + 1]

    def find(self, u: np.ndarray) -> np.ndarray:
        """Leaf index i with prefix(i) <= u < prefix(i + 1), for each u in [0, total)."""
        u = np.array(u, dtype=np.float64)
        pos = np.ones(u.shape, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * pos
            left_sum = self.nodes[left]
            right = u >= left_sum
            u = np.where(right, u - left_sum, u)
            pos = np.where(right, left + 1, left)
        return pos - self.n_leaves


class ReplayBuffer:
    """Uniform (default) or prioritized replay over `capacity` frame slots.

    `capacity` bounds memory exactly (see nbytes); the number of transitions it holds is capacity minus one
    slot per stored segment (>= 95% of capacity for the paper's 20-step episodes).
    """

    def __init__(self, capacity: int, *, n_step: int = 1, gamma: float = 0.99, prioritized: bool = False,
                 alpha: float = 0.6, beta: float = 0.4, priority_eps: float = 1e-6,
                 frame_shape: tuple[int, ...] = FRAME_SHAPE, n_actions: int = N_ACTIONS):
        if capacity < 2:
            raise ValueError("capacity must be >= 2")
        if n_step < 1:
            raise ValueError("n_step must be >= 1")
        self.capacity = capacity
        self.n_step = n_step
        self.gamma = gamma
        self.prioritized = prioritized
        self.alpha = alpha
        self.beta = beta
        self.priority_eps = priority_eps
        self.frame_shape = tuple(frame_shape)
        self.n_actions = n_actions

        self.frames = np.zeros((capacity, *self.frame_shape), dtype=np.uint8)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.returns = np.zeros(capacity, dtype=np.float32)  # n-step return from this slot
        self.n_steps = np.zeros(capacity, dtype=np.int64)  # bootstrap slot = slot + n_steps
        self.terminated = np.zeros(capacity, dtype=bool)
        self.truncated = np.zeros(capacity, dtype=bool)
        self.valid = np.zeros(capacity, dtype=bool)  # a transition starts at this slot
        self.version = np.full(capacity, -1, dtype=np.int64)
        self.stamps = np.full(capacity, -1, dtype=np.int64)
        self.tree = SumTree(capacity) if prioritized else None
        self.max_priority = 1.0

        self.ptr = 0  # next slot to write
        self.slots_written = 0  # ever; also the stamp source
        self.n_transitions = 0
        self.dropped_priority_updates = 0  # stale or non-finite, counted not raised
        self._builder = SegmentBuilder()

    def __len__(self) -> int:
        return self.n_transitions

    @property
    def nbytes(self) -> int:
        arrays = [self.frames, self.actions, self.returns, self.n_steps, self.terminated, self.truncated,
                  self.valid, self.version, self.stamps]
        return sum(a.nbytes for a in arrays) + (self.tree.nodes.nbytes if self.tree is not None else 0)

    # ---- insertion ------------------------------------------------------------------------------------

    def add_segment(self, segment: Segment) -> int:
        """Store a segment (checked first; SegmentError if malformed). Returns the transitions added."""
        seg = segment.checked(self.frame_shape, self.n_actions)
        t = len(seg)
        if t + 1 > self.capacity:
            raise SegmentError(f"segment of {t} steps needs {t + 1} slots, capacity is {self.capacity}")
        slots = (self.ptr + np.arange(t + 1)) % self.capacity
        steps = slots[:-1]

        self.n_transitions -= int(self.valid[slots].sum())
        self.frames[slots] = seg.frames
        returns, n_steps, term, trunc = self._windows(seg)
        self.actions[steps] = seg.actions
        self.returns[steps] = returns
        self.n_steps[steps] = n_steps
        self.terminated[steps] = term
        self.truncated[steps] = trunc
        self.version[steps] = -1 if seg.weights_version is None else seg.weights_version
        self.valid[steps] = True
        self.valid[slots[-1]] = False  # the segment's last frame starts no transition
        self.stamps[slots] = self.slots_written + np.arange(t + 1)
        if self.tree is not None:
            raw = np.full(t, self.max_priority) if seg.priorities is None else seg.priorities
            self.max_priority = max(self.max_priority, float(raw.max()))
            self.tree.set(slots, np.append(self._scaled(raw), 0.0))

        self.ptr = int((self.ptr + t + 1) % self.capacity)
        self.slots_written += t + 1
        self.n_transitions += t
        return t

    def _windows(self, seg: Segment):
        """Per step: n-step return, window length, and whether the window ends terminated / truncated."""
        t = len(seg)
        start = np.arange(t)
        n_steps = np.minimum(self.n_step, t - start)
        returns = np.zeros(t, dtype=np.float64)
        for k in range(self.n_step):
            inside = k < n_steps
            returns[inside] += self.gamma ** k * seg.rewards[start[inside] + k]
        reaches_end = start + n_steps == t
        return returns.astype(np.float32), n_steps, reaches_end & seg.terminated[-1], \
            reaches_end & seg.truncated[-1]

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool, truncated: bool) -> None:
        """One transition. Steps are staged into a segment, stored when the episode ends (or every 64
        steps, or on flush()); a step whose obs is not the previous next_obs starts a new segment."""
        last = self._builder.last_frame
        obs = np.asarray(obs, dtype=np.uint8).reshape(self.frame_shape)
        if last is None or not np.array_equal(last, obs):
            self._store(self._builder.start(obs))
        next_obs = np.asarray(next_obs, dtype=np.uint8).reshape(self.frame_shape)
        self._store(self._builder.step(action, reward, next_obs, terminated, truncated))

    def flush(self) -> None:
        """Store the steps add() has staged."""
        self._store(self._builder.flush())

    def _store(self, seg: Segment | None) -> None:
        if seg is not None:
            self.add_segment(seg)

    # ---- sampling -------------------------------------------------------------------------------------

    def sample(self, batch_size: int, rng: np.random.Generator, beta: float | None = None) -> Batch:
        if self.n_transitions == 0:
            raise ValueError("replay holds no transitions yet")
        if self.tree is None:
            idx = self._uniform_slots(batch_size, rng)
            weights = np.ones(batch_size, dtype=np.float32)
        else:
            idx, weights = self._prioritized_slots(batch_size, rng, self.beta if beta is None else beta)
        n_steps = self.n_steps[idx]
        return Batch(
            obs=self.frames[idx], actions=self.actions[idx], rewards=self.returns[idx],
            next_obs=self.frames[(idx + n_steps) % self.capacity], terminated=self.terminated[idx],
            truncated=self.truncated[idx], n_steps=n_steps, indices=idx, stamps=self.stamps[idx],
            is_weights=weights, weights_version=self.version[idx],
        )

    def _uniform_slots(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        # Rejection sampling: uniform over used slots, keep those that start a transition. At least half of
        # the slots do (segments have >= 1 step), so this takes ~1-2 rounds; accepted draws stay i.i.d.
        used = min(self.slots_written, self.capacity)
        found: list[np.ndarray] = []
        need = batch_size
        for _ in range(32):
            draw = rng.integers(0, used, size=2 * need)
            draw = draw[self.valid[draw]][:need]
            found.append(draw)
            need -= draw.size
            if need == 0:
                return np.concatenate(found)
        return np.concatenate(found + [rng.choice(np.flatnonzero(self.valid), size=need)])

    def _prioritized_slots(self, batch_size: int, rng: np.random.Generator, beta: float):
        total = self.tree.total
        # Stratified: one draw in each of batch_size equal slices of the total mass (Schaul et al. 2016).
        u = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        idx = self.tree.find(np.minimum(u, np.nextafter(total, 0)))
        bad = ~self.valid[idx] | (self.tree.get(idx) <= 0)  # float rounding at a slice edge; rare
        if bad.any():
            idx[bad] = self.tree.find(rng.random(int(bad.sum())) * total)
            still = ~self.valid[idx]
            if still.any():
                idx[still] = rng.choice(np.flatnonzero(self.valid), size=int(still.sum()))
        probs = self.tree.get(idx) / total
        weights = (self.n_transitions * probs) ** -beta
        return idx, (weights / weights.max()).astype(np.float32)  # normalised by the batch maximum

    def update_priorities(self, indices: np.ndarray, td_abs: np.ndarray, stamps: np.ndarray | None = None) -> int:
        """Set raw priorities |TD| for sampled slots. Entries whose slot was overwritten since sampling (stamp
        changed), that no longer hold a transition, or whose value is not finite and >= 0 are dropped and
        counted in dropped_priority_updates. Returns the number applied."""
        if self.tree is None:
            return 0
        indices = np.asarray(indices, dtype=np.int64)
        td_abs = np.asarray(td_abs, dtype=np.float64)
        if indices.shape != td_abs.shape or indices.ndim != 1:
            raise ValueError(f"indices {indices.shape} and priorities {td_abs.shape} must be equal 1-D shapes")
        ok = (indices >= 0) & (indices < self.capacity) & np.isfinite(td_abs) & (td_abs >= 0)
        ok[ok] &= self.valid[indices[ok]]
        if stamps is not None:
            ok[ok] &= self.stamps[indices[ok]] == np.asarray(stamps)[ok]
        self.dropped_priority_updates += int((~ok).sum())
        if ok.any():
            self.max_priority = max(self.max_priority, float(td_abs[ok].max()))
            self.tree.set(indices[ok], self._scaled(td_abs[ok]))
        return int(ok.sum())

    def _scaled(self, raw: np.ndarray) -> np.ndarray:
        return (np.asarray(raw, dtype=np.float64) + self.priority_eps) ** self.alpha
