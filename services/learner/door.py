"""The learner's door: what a Transitions segment must hold to reach the replay, and how much each source
may send. The router's access control decides who may publish experience; the door decides what of it the
learner believes. A stolen or buggy actor can then no longer steer the policy with rewards the MDP does not
have, nor fill the replay and run epsilon's step count down beyond its quota.

Size: a payload larger than the longest segment can be (max_payload_bytes, about 0.6 MB) is dropped in
Zenoh's callback before it is copied ("too_large"): the wire format allows 64 MB, and the inbox holds 4096.

Values (beyond what the wire format checks):
- length: at most max_segment_steps (64, DQNConfig.segment_len; actors and the bridge cut at 20, the
  paper's episode cap) ("segment_too_long"): the wire allows 1000, far more than any episode has;
- rewards: only the MDP's (core/mdp.py): REWARD_OUT_OF_RANGE -1, REWARD_STEP -0.05, REWARD_SUCCESS +1, each
  within REWARD_TOLERANCE (float32 rounding); -1 and +1 only on a terminating step, -0.05 only on one
  that does not terminate ("reward_out_of_range", "reward_inconsistent");
- actions: within the rig's action space (n_actions) ("action_out_of_range");
- priorities, when sent: finite, >= 0 and at most priority_bound(gamma), the largest |TD error| that rewards
  in [-1, 1] allow ("priority_out_of_range").

Quota: a token bucket per source key (the key the sample arrived on, which the router checked against the
sender's identity), refilled at `source_rate` transitions per second up to `source_rate * burst_s` (at least
one longest segment). A segment is admitted only if its source's bucket holds its steps; the rest is dropped
and counted ("over_quota"). A source whose bucket is empty is dropped in Zenoh's callback, before its payload
is copied or queued, so a flood does not fill the inbox that the other sources share. All sources together
have one more bucket of `total_sources` (4) sources' rate and burst: the actor identity may publish under any
actor* key, and a sender cycling through new keys (each starting with a full bucket) is bounded by it
("over_total"). The default, 500 transitions/s per source (2000 in all), is above what a learner can use from
one actor (one transition per update at the default replay ratio; a learner here makes 15-150 updates/s), and
a burst of 3000 covers the warm-up of learning_starts = 2000 from a single actor. It bounds floods; it does
not make a sender honest: within its quota a source still sends what it likes.

Credit: whatever the sources, the learner admits no more than it can use, the `wanted_transitions` it
publishes for the actors' throttle plus `credit_margin` ("not_wanted"; dropped in Zenoh's callback while the
credit is used up). Honest actors throttle to exactly that figure, so only a flood meets this limit; with it
the replay's turnover and epsilon's env_steps keep the learner's pace (one transition per update at the
default replay ratio), as in `facefind train`, whatever a source sends. It is not fair: the actors throttle
on one shared credit (wanted - inserted), so while a flood takes it they wait, and they have it back
`credit_margin` updates after the flood stops.

Counted per reason and per source: refused segments (`refused`), admitted transitions (`admitted`).
"""

from __future__ import annotations

import threading
from collections import Counter, OrderedDict
from dataclasses import dataclass

import numpy as np

from facefind_common.core.mdp import MAX_STEPS, REWARD_OUT_OF_RANGE, REWARD_STEP, REWARD_SUCCESS, STATE_SIZE
from facefind_common.transport import wire
from facefind_common.utils.ratelimit import KeyedBuckets, TokenBucket

REWARDS = (REWARD_OUT_OF_RANGE, REWARD_STEP, REWARD_SUCCESS)
TERMINAL_REWARDS = (REWARD_OUT_OF_RANGE, REWARD_SUCCESS)
REWARD_TOLERANCE = 1e-6


@dataclass(frozen=True)
class DoorConfig:
    source_rate: float = 500.0  # transitions per second per source key; 0: no quota
    burst_s: float = 6.0  # a bucket holds this many seconds of its rate (and at least one largest segment)
    max_sources: int = 256  # buckets and counts kept; the least recently seen source goes first
    max_segment_steps: int = 64  # DQNConfig.segment_len, the longest segment anything here sends
    total_sources: float = 4.0  # all sources together: at most this many sources' rate and burst
    # transitions admitted beyond wanted_transitions (honest actors overshoot it by about a segment each);
    # after a flood the actors wait this many updates for credit again. None: no cap
    credit_margin: int | None = 100


def priority_bound(gamma: float) -> float:
    """The largest |TD| that rewards in [-1, 1] allow: |Q| <= R / (1 - gamma) (R * MAX_STEPS undiscounted,
    episodes end there), so |r + gamma Q' - Q| <= R + 2 * that."""
    r = max(abs(x) for x in REWARDS)
    q = r * (min(1.0 / (1.0 - gamma), MAX_STEPS) if gamma < 1.0 else MAX_STEPS)
    return r + 2.0 * q


def value_problem(msg: wire.Transitions, n_actions: int, max_priority: float,
                  max_steps: int = DoorConfig.max_segment_steps) -> str | None:
    """Why this segment may not enter the replay (a reason key), or None."""
    if msg.n_steps > max_steps:
        return "segment_too_long"
    rewards = np.asarray(msg.rewards, dtype=np.float64)
    near = [np.abs(rewards - v) <= REWARD_TOLERANCE for v in REWARDS]
    if not np.logical_or.reduce(near).all():
        return "reward_out_of_range"
    terminal = np.logical_or.reduce([np.abs(rewards - v) <= REWARD_TOLERANCE for v in TERMINAL_REWARDS])
    if not np.array_equal(terminal, np.asarray(msg.terminated, dtype=bool)):
        return "reward_inconsistent"
    if msg.actions.size and int(np.max(msg.actions)) >= n_actions:
        return "action_out_of_range"
    if msg.priorities is not None:
        p = np.asarray(msg.priorities, dtype=np.float64)
        if not (np.isfinite(p).all() and p.min() >= 0.0 and p.max() <= max_priority):
            return "priority_out_of_range"
    return None


def source_of(key: str) -> str:
    """'facefind/arm/transitions/actor-0' -> 'actor-0': the key's last chunk, which the router checked."""
    return str(key).rsplit("/", 1)[-1]


class Door:
    """The quota buckets and the per-source ledger. `admits_key` runs on Zenoh's receive thread (Inbox's
    `admit` hook), the rest on the learner's."""

    def __init__(self, cfg: DoorConfig = DoorConfig()):
        self.cfg = cfg
        capacity = max(cfg.source_rate * cfg.burst_s, float(cfg.max_segment_steps))
        self.buckets = KeyedBuckets(cfg.source_rate, capacity, cfg.max_sources)
        self.total = TokenBucket(cfg.source_rate * cfg.total_sources, capacity * cfg.total_sources)
        self._lock = threading.Lock()
        self.admitted: OrderedDict[str, int] = OrderedDict()  # source -> transitions admitted
        self.refused: OrderedDict[str, Counter[str]] = OrderedDict()  # source -> reason -> segments refused
        self.totals: Counter[str] = Counter()  # reason -> segments refused, all sources
        self.credit_open = True  # the learner's: False while it has all the transitions it can use

    @property
    def max_payload_bytes(self) -> int:
        """The largest a valid segment of max_segment_steps can be: its frames, poses, faces, per-step
        arrays and msgpack framing (generously)."""
        return (self.cfg.max_segment_steps + 1) * (STATE_SIZE * STATE_SIZE + 512) + 65536

    def admits_key(self, key: str, payload_bytes: int = 0) -> bool:
        """False (and counted) for a payload too large to be a segment, or when the key's bucket or the total
        one is empty: the sample is then dropped unread."""
        source = source_of(key)
        if payload_bytes > self.max_payload_bytes:
            self.refuse(source, "too_large")
            return False
        if not self.credit_open:
            self.refuse(source, "not_wanted")
            return False
        if self.cfg.source_rate <= 0:
            return True
        if self.buckets.available(source) < 1.0:
            self.refuse(source, "over_quota")
            return False
        with self._lock:
            empty = self.total.available() < 1.0
        if empty:
            self.refuse(source, "over_total")
        return not empty

    def take(self, source: str, n_steps: int) -> str | None:
        """None if `source` may add n_steps transitions now (its bucket and the total pay for them), else the
        reason: "over_quota" (its own bucket) or "over_total"."""
        if self.cfg.source_rate <= 0:
            return None
        with self._lock:
            if self.buckets.available(source) < n_steps:
                return "over_quota"
            if not self.total.take(n_steps):
                return "over_total"
            self.buckets.take(source, n_steps)
        return None

    def refuse(self, source: str, reason: str) -> None:
        with self._lock:
            self._row(self.refused, source, Counter)[reason] += 1
            self.totals[reason] += 1
            first = self.totals[reason] == 1
        if first:  # one log line per reason (a sender cycling keys cannot fill the log); stats count the rest
            print(f"learner: refused a segment from {source[:64]}: {reason} (counted in stats refused/{reason}, "
                  f"source/<id>/refused/{reason})", flush=True)

    def admit(self, source: str, n_steps: int) -> None:
        with self._lock:
            self.admitted[source] = self._row(self.admitted, source, int) + n_steps

    def _row(self, table: OrderedDict, source: str, make):
        if source not in table:
            table[source] = make()
            while len(table) > self.cfg.max_sources:
                table.popitem(last=False)
        table.move_to_end(source)
        return table[source]

    def stats(self, max_entries: int) -> dict[str, int]:
        """Stats entries: refused/<reason> totals, then per source (busiest first, as many as fit in
        max_entries) source/<id>/admitted and source/<id>/refused/<reason>. Ids are cut to 24 characters, so
        that every key fits a Stats key (64)."""
        with self._lock:
            out: dict[str, int] = {f"refused/{r}": n for r, n in sorted(self.totals.items())}
            out["sources"] = len(set(self.admitted) | set(self.refused))
            sources = sorted(set(self.admitted) | set(self.refused),
                             key=lambda s: -(self.admitted.get(s, 0) + sum(self.refused.get(s, {}).values())))
            for s in sources:
                row = {f"source/{s[:24]}/admitted": self.admitted.get(s, 0)}
                row.update({f"source/{s[:24]}/refused/{r}": n for r, n in sorted(self.refused.get(s, {}).items())})
                if len(out) + len(row) > max_entries:
                    break
                out.update(row)
        return out
