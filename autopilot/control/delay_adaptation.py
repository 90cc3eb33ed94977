# delay_adaptation.py - which loop delay to design for, and the design done off the frame path
"""Follows the measured loop delay and has the LQR redesigned when it moves.

The delays come from TIMESYNC on the simulator link (`autopilot.links.sim_link`), in
simulated time: a whole number of frames. The window holds the last ``WINDOW`` of them
(10 s at 25 Hz); the design must cover its shortest and longest. A wider spread, or a
delay outside the design's range, asks for a new design at once; a narrower one only
once the whole window has shown it, by two frames or more at an end (no flapping: with
a 2 s window a jittered link's rare extremes left and came back, and the law was
redesigned every 2 to 5 s, each a second of the worker's CPU).

A design takes milliseconds with a short delay, and a second or more with a long,
jittered one (a discrete Riccati equation of up to 116 states and the loop's
eigenvalues, for each R scale tried). It runs in a worker process, started on the
first delay seen, at a lower priority (nice +10): on a thread it held the interpreter
lock for up to 140 ms at a time, and the frame loop, starved, sent no command for
0.5 s (the simulator cut the motors). The frame path only polls for the result. With
no delay (lockstep, or a link that adds none) it is the paper's K.

The design for 0..1 frames, the one every real-time start needs (its first cycles are a
frame late now and then), is made at construction, before the frame loop runs (~30 ms):
the worker's spawn and imports took 4-5 s, and arming waited for them.
"""
from __future__ import annotations

import os
import signal
from collections import deque
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

from autopilot.control.config import ControllerConfig
from autopilot.control.delay_lqr import DelayDesign, delay_frames, design_for_delay
from autopilot.vehicle.params import VehicleParams

if TYPE_CHECKING:   # the pool's modules come with the first design, not at the start
    from concurrent.futures import Future, ProcessPoolExecutor

__all__ = ["DelayAdaptation", "WINDOW", "SHRINK_FRAMES"]

WINDOW = 250          # delays kept (10 s at 25 Hz)
SHRINK_FRAMES = 2     # a range narrows only when the window is this much inside it
WORKER_NICENESS = 10  # the design worker yields the CPU to the frame loop
ONE_FRAME = (0, 1)    # the delays [frames] designed for at construction


def _start_worker() -> None:
    """The worker yields the CPU, and leaves SIGINT and SIGTERM to its parent (a Ctrl-C
    reaches the whole process group; the parent stops it, ``close``)."""
    os.nice(WORKER_NICENESS)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class DelayAdaptation:
    """Measured delays in, a design (or "the paper's K") out, when one is ready."""

    def __init__(self, vehicle: VehicleParams, config: ControllerConfig,
                 design: Callable = design_for_delay, law: str = "LQR"):
        """design(vehicle, config, lo_frames, hi_frames): the law for those delays, run
        in the worker (a module-level function: it is pickled there); law: its name in
        the refusals ("LQR", "PID")."""
        self._design = design
        self._law = law
        self._window: deque = deque(maxlen=WINDOW)
        self._new = False             # delays came since the window was last judged
        self._late_seen = False       # a delay of a frame or more was ever measured
        self._range = (0, 0)          # the delays [frames] the flown law is for
        self._job: Future | None = None
        self._job_range = (0, 0)
        self._pool: ProcessPoolExecutor | None = None
        self._ready: dict[tuple[int, int], object] = {}   # designs made here, by range
        self.configure(vehicle, config)
        self._ready[ONE_FRAME] = design(vehicle, config, *ONE_FRAME)

    @property
    def designing(self) -> bool:
        """A design is under way on the worker."""
        return self._job is not None

    @property
    def range_frames(self) -> tuple[int, int]:
        """The shortest and longest delay [frames] the law flown now is designed for."""
        return self._range

    def unfit(self, design_unfit: str | None = None) -> str | None:
        """Why the law flown now cannot fly the delays measured (a redesign under way or
        asked for, or the design's own `design_unfit`: no R scale of the LQR was stable
        at all of them, the PID too slow), or None."""
        window = self._window
        if not window:
            return None
        lo, hi = min(window), max(window)
        cur_lo, cur_hi = self._range
        if self.designing or lo < cur_lo or hi > cur_hi:
            return f"{self._law} redesign for the loop delay"
        return design_unfit

    def configure(self, vehicle: VehicleParams, config: ControllerConfig) -> None:
        """The vehicle or the weights changed: the next poll designs anew (if delayed)."""
        self._vehicle, self._config = vehicle, config
        self._ready.clear()           # made for the old ones: the worker designs anew
        if self._range != (0, 0):
            self._range = (-1, -1)    # no design is for this: redo it
            self._new = True

    def add(self, delays_s: Iterable[float]) -> None:
        rate = self._config.rate_hz
        frames = [delay_frames(d, rate) for d in delays_s]
        self._window.extend(frames)
        self._late_seen = self._late_seen or any(frames)
        self._new = True

    def poll(self) -> DelayDesign | object | None | bool:
        """A new design to fly (what `design` returned: a DelayDesign, or the PID's
        gains), None for the law of no delay, or False: keep the law flown now. Starts a
        design when the window asks for one."""
        job = self._job
        if job is not None:
            if not job.done():
                return False
            self._job = None
            self._range = self._job_range
            return job.result()      # a design that raised raises here: the core says it
        if not self._new:             # (the frame path's usual case: one test)
            return False
        self._new = False
        wanted = self._wanted()
        if wanted is None:
            return False
        if wanted == (0, 0):
            self._range = wanted
            return None
        for covered, design in self._ready.items():   # (1, 1) flies the 0..1 design
            if covered[0] <= wanted[0] and wanted[1] <= covered[1]:
                self._range = covered
                return design
        if self._pool is None:
            # spawn: a fresh interpreter, nothing of this process's state (sockets, the
            # instance lock) inherited
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor
            self._pool = ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                initializer=_start_worker)
        self._job_range = wanted
        self._job = self._pool.submit(self._design, self._vehicle, self._config, *wanted)
        return False

    def close(self) -> None:
        """Stop the worker (a design under way is dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            self._job = None

    def _wanted(self) -> tuple[int, int] | None:
        """The range to design for, if it differs from the flown one enough."""
        window = self._window
        if not window:
            return None
        lo, hi = min(window), max(window)
        if self._late_seen:
            # A loop that was late once (real time) will be again, and more often than
            # 25 Hz of TIMESYNC shows: never back to the paper's K, which is unstable one
            # frame late (a starved x2 flight that went back lost 12 mm of height RMS)
            hi = max(hi, 1)
        cur_lo, cur_hi = self._range
        if lo < cur_lo or hi > cur_hi:
            return lo, hi
        if len(window) == WINDOW and (lo >= cur_lo + SHRINK_FRAMES
                                      or hi <= cur_hi - SHRINK_FRAMES):
            return lo, hi
        return None
