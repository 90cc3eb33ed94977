# lowpass.py - second-order Butterworth low-pass on 3-vectors, one sample at a time
"""The filter PX4 puts on the gyro before its rate controller (IMU_GYRO_CUTOFF).

The LQR's rate columns multiply the gyro's white noise straight into the torques;
a 2nd-order Butterworth at a cutoff well above the closed loop's bandwidth takes
most of that noise out for a few milliseconds of delay. The coefficients are the
bilinear transform of the analogue prototype in closed form, as PX4's LowPassFilter2p
computes them (the same as ``scipy.signal.butter(2, ...)`` to rounding, which the tests
check; scipy.signal would cost the autopilot 48 MB and 0.8 s of start-up for five
numbers); the per-sample recursion is plain floats (one call per IMU sample, where
numpy's per-call cost would dominate).
"""
from __future__ import annotations

import math

__all__ = ["LowPass2p", "butterworth2"]


def butterworth2(cutoff_hz: float, sample_rate_hz: float
                 ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(b, a) of the 2nd-order digital Butterworth low-pass, a[0] = 1.

    H(s) = 1 / (s^2 + sqrt(2) s + 1) at the pre-warped cutoff, s = (z - 1) / (w (z + 1))
    with w = tan(pi fc / fs), so the -3 dB point falls exactly on `cutoff_hz` [Hz].
    """
    if not 0.0 < cutoff_hz < 0.5 * sample_rate_hz:
        raise ValueError(f"cutoff {cutoff_hz} Hz must be in (0, {0.5 * sample_rate_hz}) Hz")
    w = math.tan(math.pi * cutoff_hz / sample_rate_hz)
    w2, sw = w * w, math.sqrt(2.0) * w
    c = 1.0 + sw + w2
    b0 = w2 / c
    return (b0, 2.0 * b0, b0), (1.0, 2.0 * (w2 - 1.0) / c, (1.0 - sw + w2) / c)


class LowPass2p:
    """Butterworth low-pass of order 2 on three channels (direct form II transposed).

    Parameters
    ----------
    sample_rate_hz : float
        Rate of the samples fed to `apply` [Hz].
    cutoff_hz : float
        -3 dB frequency [Hz], below the Nyquist frequency.
    """

    __slots__ = ("b", "a", "_z1", "_z2", "_primed")

    def __init__(self, sample_rate_hz: float, cutoff_hz: float):
        self.b, self.a = butterworth2(cutoff_hz, sample_rate_hz)   # a[0] == 1
        self._z1 = [0.0, 0.0, 0.0]
        self._z2 = [0.0, 0.0, 0.0]
        self._primed = False

    def apply(self, x) -> tuple[float, float, float]:
        """Filter one sample; the first sample sets the state as if held forever."""
        b0, b1, b2 = self.b
        _, a1, a2 = self.a
        z1, z2 = self._z1, self._z2
        if not self._primed:
            # Steady state for a constant input u: y = u, z1 = u - b0 u, z2 = b2 u - a2 u.
            for i in range(3):
                z1[i] = (1.0 - b0) * x[i]
                z2[i] = (b2 - a2) * x[i]
            self._primed = True
        out = []
        for i in range(3):
            xi = x[i]
            y = b0 * xi + z1[i]
            z1[i] = b1 * xi - a1 * y + z2[i]
            z2[i] = b2 * xi - a2 * y
            out.append(y)
        return out[0], out[1], out[2]
