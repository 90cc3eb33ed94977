# cycle_stats.py - percentiles of the autopilot's cycle time without storing every sample
"""A fixed-bin histogram: constant cost per cycle, any percentile on demand."""
from __future__ import annotations

__all__ = ["CycleHistogram"]


class CycleHistogram:
    """Cycle times in 1 us bins up to 20 ms: O(1) to add, percentiles on demand."""

    def __init__(self, max_us: int = 20_000):
        self.counts = [0] * (max_us + 1)
        self.n = 0
        self.max_us = 0.0

    def add(self, us: float) -> None:
        self.counts[min(int(us), len(self.counts) - 1)] += 1
        self.n += 1
        if us > self.max_us:
            self.max_us = us

    def percentile(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile [us]; NaN when empty."""
        if self.n == 0:
            return float("nan")
        target, seen = p / 100.0 * self.n, 0
        for us, c in enumerate(self.counts):
            seen += c
            if seen >= target:
                return float(us + 1)
        return float(len(self.counts))
