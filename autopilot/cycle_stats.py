# cycle_stats.py - the autopilot's cycle times: percentiles, and the load on the frame budget
"""A fixed-bin histogram (constant cost per cycle, any percentile on demand) and a
smoothed load with an overrun count, both without storing every sample."""
from __future__ import annotations

__all__ = ["CycleHistogram", "CycleLoad"]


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


class CycleLoad:
    """The share of its budget a cycle uses, smoothed over about `frames` cycles, and
    the cycles that ran over the budget (real-time mode: each is a late command).

    Parameters
    ----------
    budget_us : float
        A cycle's budget [us]: one simulator frame (4000 us at 250 Hz).
    frames : int
        Smoothing length of the share (first-order, 250 cycles: about 1 s at 250 Hz).
    """

    def __init__(self, budget_us: float, frames: int = 250):
        self.budget_us = budget_us
        self._k = 1.0 / frames
        self.share = 0.0
        self.overruns = 0

    def add(self, us: float) -> None:
        self.share += self._k * (us / self.budget_us - self.share)
        if us > self.budget_us:
            self.overruns += 1

    @property
    def permille(self) -> int:
        """SYS_STATUS.load: permille of the budget, 0..1000 (the field's range)."""
        return min(1000, round(1000.0 * self.share))
