# truth.py - the simulator's ground-truth CSV: one row per sensor frame
"""Ground-truth log of a simulated flight (``python -m sitl --truth FILE``).

One row per sensor frame, the state the frame was sampled from, with the header
`HEADER` (pinned in docs/mavlink_interface.md). Floats are written with ``repr``, the
shortest text that reads back to the same double, so a lockstep run with the same seed
gives a byte-identical file. Writes go through a 1 MiB buffer; `TruthWriter.close`
(or leaving the ``with`` block) flushes it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["HEADER", "COLUMNS", "TruthWriter", "read_truth"]

COLUMNS = ("time_s", "east_m", "north_m", "up_m", "v_east_m_s", "v_north_m_s", "v_up_m_s",
           "qw", "qx", "qy", "qz", "p_rad_s", "q_rad_s", "r_rad_s", "lat_deg", "lon_deg",
           "alt_m", "omega1_rad_s", "omega2_rad_s", "omega3_rad_s", "omega4_rad_s", "armed")
HEADER = ",".join(COLUMNS) + "\n"
_ROW = ",".join(["%r"] * (len(COLUMNS) - 1)) + ",%d\n"
_BUFFER_BYTES = 1 << 20


class TruthWriter:
    """Buffered CSV writer for the true state.

    Parameters
    ----------
    path : path-like
        File to create (overwritten if it exists).
    """

    __slots__ = ("path", "_file", "rows")

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self._file = open(self.path, "w", buffering=_BUFFER_BYTES, newline="")
        self._file.write(HEADER)
        self.rows = 0

    def write(self, time_s: float, x: Sequence[float], geodetic: Sequence[float],
              omega_rad_s: Sequence[float], armed: bool) -> None:
        """Append one row.

        Parameters
        ----------
        time_s : float
            Simulated time of the frame [s].
        x : sequence of 13 floats
            Plant state: ENU position [m] (relative to home), ENU velocity [m/s],
            quaternion body FLU -> ENU (w, x, y, z), body FLU rates [rad/s].
        geodetic : (lat [deg], lon [deg], alt [m AMSL])
        omega_rad_s : sequence of 4 floats
            Rotor speeds 1..4 [rad/s].
        armed : bool
            Armed bit of the actuator command in force.
        """
        self._file.write(_ROW % (time_s, *x, *geodetic, *omega_rad_s, armed))
        self.rows += 1

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "TruthWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_truth(path: Path | str) -> dict[str, np.ndarray]:
    """Read a truth CSV back as one float array per column (for tests and analysis).

    Raises
    ------
    ValueError
        If the file does not start with `HEADER`.
    """
    with open(path) as f:
        first = f.readline()
        if first != HEADER:
            raise ValueError(f"{path}: not a truth CSV (header {first!r})")
        data = np.loadtxt(f, delimiter=",", ndmin=2).reshape(-1, len(COLUMNS))
    return {name: data[:, i] for i, name in enumerate(COLUMNS)}
