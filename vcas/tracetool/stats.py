"""Streaming statistics of frame intervals: constant memory whatever the trace length.

Count, sum (mean), min and max are exact. Quantiles (the inspector reports p99) come from a
log-spaced histogram with ``BINS_PER_OCTAVE`` = 1024 bins per doubling above 1 us, stored
sparsely (only bins that occur; at most about 41 k bins between 1 us and 10^6 s):

    bin(dt) = floor(1024 * log2(dt / 1 us))             (dt < 1 us -> bin -1)
    upper(b) = 1 us * 2 ** ((b + 1) / 1024)

Memory: at most one counter per bin that occurs, so an id whose intervals spread over 1 ms ..
10 s holds at most about 13.6 k counters however long the trace; a periodic id holds a few
dozen. The nearest-rank quantile is reported as the upper edge of the bin holding it (clamped to the
exact min/max), so it is never below the true value and at most ``RELATIVE_RESOLUTION`` =
2**(1/1024) - 1 = 0.068 % above it: 6.8 us at a 10 ms cycle.
"""
from __future__ import annotations

import math

__all__ = ["BINS_PER_OCTAVE", "RELATIVE_RESOLUTION", "IntervalStats"]

BINS_PER_OCTAVE = 1024
FLOOR_S = 1e-6
RELATIVE_RESOLUTION = 2 ** (1 / BINS_PER_OCTAVE) - 1
_SCALE = BINS_PER_OCTAVE
_LOG2_FLOOR = math.log2(FLOOR_S)


class IntervalStats:
    """Intervals (seconds) added one at a time."""

    __slots__ = ("count", "total", "min", "max", "hist")

    def __init__(self) -> None:
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf
        self.hist: dict[int, int] = {}

    def add(self, dt: float) -> None:
        self.count += 1
        self.total += dt
        if dt > self.max:
            self.max = dt
        if dt < self.min:
            self.min = dt
        b = int((math.log2(dt) - _LOG2_FLOOR) * _SCALE) if dt >= FLOOR_S else -1
        h = self.hist
        h[b] = h.get(b, 0) + 1

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def quantile(self, q: float) -> float | None:
        """Nearest-rank quantile (0 < q <= 1), an upper bound within RELATIVE_RESOLUTION."""
        if not self.count:
            return None
        if not 0 < q <= 1:
            raise ValueError("q must lie in (0, 1]")
        rank = max(1, math.ceil(q * self.count))
        seen = 0
        for b in sorted(self.hist):
            seen += self.hist[b]
            if seen >= rank:
                upper = FLOOR_S * 2 ** ((b + 1) / _SCALE)
                return min(max(upper, self.min), self.max)
        return self.max  # pragma: no cover - counts always add up

    def quantiles(self, qs) -> list[float | None]:
        """Several nearest-rank quantiles in one pass over the bins (each as :meth:`quantile`)."""
        if not self.count:
            return [None] * len(qs)
        ranks = [max(1, math.ceil(q * self.count)) for q in qs]
        out: list = [None] * len(qs)
        order = sorted(range(len(qs)), key=lambda i: ranks[i])
        j = 0
        seen = 0
        for b in sorted(self.hist):
            seen += self.hist[b]
            while j < len(order) and seen >= ranks[order[j]]:
                upper = FLOOR_S * 2 ** ((b + 1) / _SCALE)
                out[order[j]] = min(max(upper, self.min), self.max)
                j += 1
            if j == len(order):
                break
        return out

    def count_above(self, x: float) -> int:
        """Intervals longer than ``x``: exact except for those in the one bin holding ``x``
        (within RELATIVE_RESOLUTION of it), which count when the bin's centre is above ``x``."""
        if x >= self.max:
            return 0
        if x < self.min:
            return self.count
        bx = int((math.log2(x) - _LOG2_FLOOR) * _SCALE) if x >= FLOOR_S else -1
        mid = FLOOR_S * 2 ** ((bx + 0.5) / _SCALE)
        return sum(n for b, n in self.hist.items() if b > bx or (b == bx and mid > x))

    def merged(self, other: "IntervalStats") -> "IntervalStats":
        """A new IntervalStats holding the intervals of both."""
        m = IntervalStats()
        m.count, m.total = self.count + other.count, self.total + other.total
        m.min, m.max = min(self.min, other.min), max(self.max, other.max)
        m.hist = dict(self.hist)
        for b, n in other.hist.items():
            m.hist[b] = m.hist.get(b, 0) + n
        return m

    @property
    def bins_used(self) -> int:
        return len(self.hist)
