# metrics.py - tracking figures from logged true and reference positions
"""RMS and maximum tracking errors, the figures the README and the reports quote."""
from __future__ import annotations

import numpy as np

__all__ = ["rms_by_axis", "tracking_figures"]


def rms_by_axis(error_m: np.ndarray) -> dict[str, float]:
    """{x, y, z, xyz} RMS of an (N, 3) error [m]; xyz is the RMS of the 3-D distance."""
    e = np.asarray(error_m, dtype=float)
    if len(e) == 0:
        nan = float("nan")
        return {"x": nan, "y": nan, "z": nan, "xyz": nan}
    per_axis = np.sqrt(np.mean(e * e, axis=0))
    return {"x": float(per_axis[0]), "y": float(per_axis[1]), "z": float(per_axis[2]),
            "xyz": float(np.sqrt(np.mean(np.sum(e * e, axis=1))))}


def tracking_figures(time_s: np.ndarray, position_m: np.ndarray, reference_m: np.ndarray,
                     steady_from_s: float) -> dict:
    """Whole-run and steady (t >= steady_from_s) RMS per axis, and the maximum 3-D error."""
    t = np.asarray(time_s)
    e = np.asarray(position_m) - np.asarray(reference_m)
    steady = t >= steady_from_s
    return {"rms_whole_m": rms_by_axis(e),
            "rms_steady_m": rms_by_axis(e[steady]),
            "max_error_m": float(np.max(np.linalg.norm(e, axis=1))) if len(e) else float("nan")}
