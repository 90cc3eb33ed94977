# plot.py - tracking.png: path against reference, height, and the error over time
"""One figure of a flight from a `report.Analysis` (matplotlib, Agg: no display needed).

Top view (East right, North up), height above the autopilot's origin over time, and
the error components (true minus reference, NED) over time with the circle segment
and its steady part (lap 2 on) shaded.
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gcs_scripts.report import Analysis  # noqa: E402

__all__ = ["plot_tracking"]


def _shade(ax, analysis: Analysis) -> None:
    c = analysis.circle
    if c is None:
        return
    ax.axvspan(c.start_s, c.end_s, color="tab:blue", alpha=0.08, label="circle")
    if math.isfinite(c.steady_from_s):
        ax.axvspan(c.steady_from_s, c.end_s, color="tab:blue", alpha=0.12, label="lap 2 on")


def plot_tracking(analysis: Analysis, path: Path, title: str = "") -> Path:
    """Write the tracking figure of `analysis` to `path` (PNG) and return the path."""
    t = analysis.time_s
    truth, ref, est = analysis.truth_ned_m, analysis.reference_ned_m, analysis.estimate_ned_m
    fig = plt.figure(figsize=(12, 8), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.3))
    top = fig.add_subplot(grid[:, 0])
    height = fig.add_subplot(grid[0, 1])
    error = fig.add_subplot(grid[1:, 1], sharex=height)

    top.plot(ref[:, 1], ref[:, 0], color="0.4", lw=2.5, alpha=0.6, label="reference")
    top.plot(truth[:, 1], truth[:, 0], color="tab:red", lw=0.9, label="true")
    if np.isfinite(est).any():
        top.plot(est[:, 1], est[:, 0], color="tab:green", lw=0.6, ls="--", label="estimate")
    if analysis.circle is not None:
        n, e = analysis.circle.spec.centre_ne_m
        top.plot([e], [n], "k+", ms=10, label="circle centre")
    top.set_xlabel("East [m]")
    top.set_ylabel("North [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, alpha=0.3)
    top.legend(loc="best", fontsize=8)
    top.set_title("top view")

    height.plot(t, -ref[:, 2], color="0.4", lw=2.5, alpha=0.6, label="reference")
    height.plot(t, -truth[:, 2], color="tab:red", lw=0.9, label="true")
    if np.isfinite(est).any():
        height.plot(t, -est[:, 2], color="tab:green", lw=0.6, ls="--", label="estimate")
    _shade(height, analysis)
    height.set_ylabel("height above origin [m]")
    height.grid(True, alpha=0.3)
    height.legend(loc="best", fontsize=8)
    plt.setp(height.get_xticklabels(), visible=False)

    err = analysis.error_ned_m
    for k, (name, colour) in enumerate((("x North", "tab:blue"), ("y East", "tab:orange"),
                                        ("z Down", "tab:green"))):
        error.plot(t, err[:, k], color=colour, lw=0.8, label=name)
    _shade(error, analysis)
    c = analysis.circle
    if c is not None:  # zoom on the circle: the takeoff transient would hide it
        inside = (t >= c.start_s) & (t <= c.end_s)
        if inside.any():
            span = np.nanmax(np.abs(err[inside]))
            if np.isfinite(span) and span > 0:
                error.set_ylim(-1.3 * span, 1.3 * span)
    error.set_xlabel("simulated time [s]")
    error.set_ylabel("true - reference [m]")
    error.grid(True, alpha=0.3)
    error.legend(loc="best", fontsize=8, ncol=2)

    rms = analysis.figures.get("rms_error_m", {}).get("xyz", math.nan)
    fig.suptitle(f"{title}  RMS error on the circle {rms:.3g} m (3-D)".strip())
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
