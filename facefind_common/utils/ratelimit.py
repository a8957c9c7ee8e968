"""Token buckets: at most `rate` per second on average, `capacity` at once; one bucket per key, bounded.

The learner's per-source ingest quota and weights/latest's per-querier answers both use them. Thread-safe:
Zenoh callbacks ask from its receive threads while the service's own thread takes.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict


class TokenBucket:
    """Starts full; refills at `rate` tokens per second up to `capacity`. rate <= 0: no limit."""

    def __init__(self, rate: float, capacity: float, now: float | None = None):
        self.rate = float(rate)
        self.capacity = float(capacity)
        self.tokens = self.capacity
        self.stamp = time.monotonic() if now is None else now

    @property
    def unlimited(self) -> bool:
        return self.rate <= 0

    def available(self, now: float | None = None) -> float:
        if self.unlimited:
            return float("inf")
        now = time.monotonic() if now is None else now
        self.tokens = min(self.capacity, self.tokens + max(0.0, now - self.stamp) * self.rate)
        self.stamp = now
        return self.tokens

    def take(self, n: float = 1.0, now: float | None = None) -> bool:
        """Takes n tokens if there are that many (then True); else takes none (False)."""
        if self.available(now) < n:
            return False
        if not self.unlimited:
            self.tokens -= n
        return True


class KeyedBuckets:
    """One TokenBucket per key, created full on first use. At most `max_keys` are kept: the least recently
    used goes first, so a sender cycling through new keys costs memory of `max_keys` buckets, no more."""

    def __init__(self, rate: float, capacity: float, max_keys: int = 256):
        self.rate, self.capacity, self.max_keys = float(rate), float(capacity), int(max_keys)
        self._buckets: OrderedDict[str, TokenBucket] = OrderedDict()
        self._lock = threading.Lock()

    def _bucket(self, key: str, now: float | None) -> TokenBucket:
        bucket = self._buckets.get(key)
        if bucket is None:
            bucket = self._buckets[key] = TokenBucket(self.rate, self.capacity, now)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(key)
        return bucket

    def take(self, key: str, n: float = 1.0, now: float | None = None) -> bool:
        with self._lock:
            return self._bucket(key, now).take(n, now)

    def available(self, key: str, now: float | None = None) -> float:
        with self._lock:
            return self._bucket(key, now).available(now)

    def __len__(self) -> int:
        return len(self._buckets)
