"""What a recording lets in when a sender floods it: byte rates per key and in all, and priorities.

Any identity that may publish can send as much as the router carries (docs/security.md): an actor may put a
50 MB payload on its own transitions key as fast as it likes, and on as many `actor-*` ids as it likes. So:

- `ByteRates`: a token bucket per key (`key_rate` bytes/s, `key_burst` bytes) and one for everything (`total_rate`,
  `total_burst`). A message the buckets cannot pay for is dropped before its payload is even copied, and
  counted on its key. A message larger than a bucket's burst never fits: a 50 MB blob is refused outright.
  Keys of priority HIGH are not charged (they are small and their senders are trusted by the access control:
  control, eval), nor is the weights key (the learner's; its tensors are already thinned by interval).
- `priority(topic)`: the writer's bounded backlog keeps room for what matters most: HIGH (control, eval,
  membership events, weights headers, the drops records) may fill all of it, NORMAL (transitions, episodes,
  stats, full weights) up to NORMAL_SHARE, LOW (the Foxglove mirrors, views of what is recorded anyway) up to
  LOW_SHARE. So a flood that fills the backlog drops mirrors first, experience next, control last.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

MB = 1 << 20
HIGH, NORMAL, LOW = 2, 1, 0
NORMAL_SHARE, LOW_SHARE = 0.8, 0.5  # of the writer's backlog bounds (messages and bytes)
SHARE = {HIGH: 1.0, NORMAL: NORMAL_SHARE, LOW: LOW_SHARE}
HIGH_KINDS = ("control", "eval", "membership")
MIRROR_SUFFIXES = ("/image", "/annotations", "/step", "/plot", "/calibration")
MAX_KEYS = 4096  # buckets kept; the least recently used goes first (a new key starts with a full bucket)


def priority(topic: str) -> int:
    """HIGH, NORMAL or LOW for a recording topic (module doc)."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[2] in HIGH_KINDS or topic.endswith("/weights/header") \
            or topic == "facefind/recorder/drops":
        return HIGH
    if len(parts) > 4 and topic.endswith(MIRROR_SUFFIXES):
        return LOW
    return NORMAL


def is_charged(key: str) -> bool:
    """Whether a bus key pays into ByteRates (module doc: not HIGH kinds, not the weights key)."""
    parts = key.split("/")
    return priority(key) != HIGH and not (len(parts) == 3 and parts[2] == "weights")


class _Bucket:
    __slots__ = ("tokens", "t")

    def __init__(self, tokens: float, t: float):
        self.tokens, self.t = tokens, t

    def refill(self, now: float, rate: float, burst: float) -> None:
        self.tokens = min(burst, self.tokens + (now - self.t) * rate)
        self.t = now


@dataclass(frozen=True)
class RateConfig:
    key_rate: float | None = 1 * MB  # bytes/s per key (None: no per-key bound)
    key_burst: float = 32 * MB  # bytes; a larger message on a key is always refused
    total_rate: float | None = 8 * MB  # bytes/s over every charged key (None: no bound)
    total_burst: float = 64 * MB


class ByteRates:
    """Token buckets per key and in all; `admit(key, n, now)` pays for n bytes or refuses (thread-safe)."""

    def __init__(self, cfg: RateConfig = RateConfig()):
        self.cfg = cfg
        self._keys: OrderedDict[str, _Bucket] = OrderedDict()
        self._total = _Bucket(cfg.total_burst, 0.0)
        self._lock = threading.Lock()
        self.refused = 0
        self.refused_bytes = 0

    def admit(self, key: str, n: int, now: float) -> bool:
        cfg = self.cfg
        with self._lock:
            bucket = None
            if cfg.key_rate is not None:
                bucket = self._keys.get(key)
                if bucket is None:
                    bucket = self._keys[key] = _Bucket(cfg.key_burst, now)
                    if len(self._keys) > MAX_KEYS:
                        self._keys.popitem(last=False)
                else:
                    self._keys.move_to_end(key)
                bucket.refill(now, cfg.key_rate, cfg.key_burst)
            if cfg.total_rate is not None:
                if self._total.t == 0.0:
                    self._total.t = now
                self._total.refill(now, cfg.total_rate, cfg.total_burst)
            if (bucket is not None and bucket.tokens < n) or (cfg.total_rate is not None and self._total.tokens < n):
                self.refused += 1
                self.refused_bytes += n
                return False
            if bucket is not None:
                bucket.tokens -= n
            if cfg.total_rate is not None:
                self._total.tokens -= n
            return True
