"""Rate limits (SPEC §8): a token bucket per key, behind a small interface.

``RateLimiter.hit(key)`` spends one token and answers ``None`` (go ahead) or the seconds to
wait. This module's :class:`MemoryRateLimiter` keeps its buckets in this process; a server
running several processes (SPEC §11) swaps in a shared implementation with the same method.
A limit is written ``"<n>/<second|minute|hour>"``: a burst of ``n``, refilled evenly over the
period; ``"0/minute"`` switches the limit off.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Callable, Protocol

PERIODS = {"second": 1.0, "minute": 60.0, "hour": 3600.0}


def parse(limit: str) -> tuple[int, float]:
    """``"30/minute"`` → (30, 60.0); raises ValueError with what is expected."""
    try:
        n, _, period = limit.strip().partition("/")
        count, seconds = int(n), PERIODS[period.strip().lower()]
    except (ValueError, KeyError):
        raise ValueError(f"a rate limit looks like '30/minute' (per second, minute or hour), "
                         f"not {limit!r}") from None
    if count < 0:
        raise ValueError(f"a rate limit cannot be negative: {limit!r}")
    return count, seconds


class RateLimiter(Protocol):
    def hit(self, key: str) -> float | None:
        """Spend one request for ``key``: None if allowed, else seconds until one is."""


class MemoryRateLimiter:
    """Token buckets in a dict; thread-safe; idle full buckets are dropped as it grows."""

    PRUNE_AT = 10_000
    #: no I/O: callers may spend a request on the event loop
    in_memory = True

    def __init__(self, limit: str, clock: Callable[[], float] = time.monotonic):
        self.capacity, self.period = parse(limit)
        self.rate = self.capacity / self.period if self.capacity else 0.0
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}   # key -> (tokens, at)
        self._lock = threading.Lock()

    def hit(self, key: str) -> float | None:
        if not self.capacity:
            return None
        now = self.clock()
        with self._lock:
            tokens, at = self._buckets.get(key, (float(self.capacity), now))
            tokens = min(float(self.capacity), tokens + (now - at) * self.rate)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                return (1.0 - tokens) / self.rate
            self._buckets[key] = (tokens - 1.0, now)
            if len(self._buckets) > self.PRUNE_AT:
                self._prune(now)
        return None

    def _prune(self, now: float) -> None:
        full = [k for k, (t, at) in self._buckets.items()
                if t + (now - at) * self.rate >= self.capacity]
        for k in full:
            del self._buckets[k]


def retry_after(seconds: float) -> str:
    """The ``Retry-After`` header value: whole seconds, at least 1."""
    return str(max(1, math.ceil(seconds)))
