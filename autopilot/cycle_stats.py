# cycle_stats.py - cycle times: percentiles, the load on the frame budget, stage by stage
"""A fixed-bin histogram (constant cost per cycle, any percentile on demand), a
smoothed load with an overrun count, both without storing every sample, and
`StageTimes`, where each frame's time goes (both processes' ``--stage-times``). Pure:
the callers read the clock."""
from __future__ import annotations

import math

__all__ = ["CycleHistogram", "CycleLoad", "StageTimes"]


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
    the cycles that ran over the budget (real-time mode: each is a late command, its own
    or, when the work after the answer overran, the next).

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


class StageTimes:
    """Where each frame's wall time goes, stage by stage [ns, time.perf_counter_ns].

    `stages` names the parts of a frame; `add(frame_ns, *stage_ns)` records one frame
    (``frame`` the whole iteration, so the stages add up to it but for the loop's own
    bookkeeping). Totals and counts cover every frame. Medians and p99 come from a
    reservoir of at most `SAMPLES` frames spread over the whole run: every frame until
    it is full, then every other kept one is dropped and only every 2nd, 4th, ... frame
    is kept. One `add` per frame costs about a microsecond.
    """

    SAMPLES = 4096

    def __init__(self, stages: tuple[str, ...], cpu_stages: tuple[str, ...] = ()):
        self.stages = tuple(stages)
        self._cpu = [self.stages.index(name) for name in cpu_stages]
        self.frames = 0
        self.totals = [0] * len(self.stages)
        self.frame_total = 0
        self._rows: list[tuple[int, ...]] = []   # (frame, *stages) [ns]
        self._stride = 1

    def add(self, frame_ns: int, *stage_ns: int) -> None:
        """One frame's stage times [ns], in the order of `stages`."""
        totals = self.totals
        for i, v in enumerate(stage_ns):
            totals[i] += v
        self.frame_total += frame_ns
        if self.frames % self._stride == 0:
            rows = self._rows
            rows.append((frame_ns, *stage_ns))
            if len(rows) >= self.SAMPLES:
                del rows[1::2]
                self._stride *= 2
        self.frames += 1

    def _stats(self, values: list[int], total_ns: int) -> dict:
        values = sorted(values)
        n = len(values)
        if not n:
            return {"median_us": None, "p99_us": None, "count": self.frames,
                    "total_s": total_ns * 1e-9}
        mid = n // 2
        median = values[mid] if n % 2 else (values[mid - 1] + values[mid]) / 2
        return {"median_us": median * 1e-3,
                "p99_us": values[min(n - 1, math.ceil(0.99 * n) - 1)] * 1e-3,
                "count": self.frames, "total_s": total_ns * 1e-9}

    def summary(self, process: str, mode: str) -> dict:
        """The JSON of ``--stage-times``: per stage median, p99 [us] (of the reservoir),
        count and total [s] (of every frame); ``cpu_per_frame_us``: the median of the
        sum of the `cpu_stages` per frame."""
        rows = self._rows
        cpu = self._stats([sum(r[1 + i] for i in self._cpu) for r in rows],
                          sum(self.totals[i] for i in self._cpu))
        return {"process": process, "mode": mode, "frames": self.frames,
                "samples": len(rows), "sample_every": self._stride,
                "stages": {name: self._stats([r[1 + i] for r in rows], self.totals[i])
                           for i, name in enumerate(self.stages)},
                "frame": self._stats([r[0] for r in rows], self.frame_total),
                "cpu_per_frame_us": cpu["median_us"],
                "cpu_per_frame_p99_us": cpu["p99_us"]}
