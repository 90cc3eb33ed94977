"""The 2nd-order Butterworth gyro low-pass, sample by sample, against its design."""
import math

import numpy as np
import pytest
from scipy.signal import butter, freqz

from autopilot.estimation.lowpass import LowPass2p, butterworth2

RATE_HZ, CUTOFF_HZ = 250.0, 40.0


def _steady_amplitude(freq_hz: float) -> float:
    """Amplitude of the filter's output for a unit sine, after it has settled."""
    f = LowPass2p(RATE_HZ, CUTOFF_HZ)
    out = [f.apply((math.sin(2 * math.pi * freq_hz * k / RATE_HZ), 0.0, 1.0))[0]
           for k in range(2000)]
    return float(np.max(np.abs(out[1000:])))


@pytest.mark.parametrize("freq_hz", [5.0, 20.0, CUTOFF_HZ, 80.0, 110.0])
def test_the_recursion_has_the_designed_gain(freq_hz):
    # The sample-by-sample recursion gives the gain |H| of scipy's design at each
    # frequency; at the cutoff that is -3 dB (1/sqrt 2)
    f = LowPass2p(RATE_HZ, CUTOFF_HZ)
    _, h = freqz(f.b, f.a, worN=[freq_hz], fs=RATE_HZ)
    assert _steady_amplitude(freq_hz) == pytest.approx(abs(h[0]), rel=0.01)
    if freq_hz == CUTOFF_HZ:
        assert abs(h[0]) == pytest.approx(1 / math.sqrt(2), rel=1e-6)


@pytest.mark.parametrize("cutoff_hz, rate_hz", [(40.0, 250.0), (30.0, 250.0), (1.0, 1000.0),
                                                 (124.0, 250.0)])
def test_the_closed_form_is_scipys_butterworth(cutoff_hz, rate_hz):
    # The bilinear transform written out gives scipy.signal.butter's coefficients (its
    # zero-pole route) to rounding, from a very low cutoff to one near Nyquist
    b, a = butterworth2(cutoff_hz, rate_hz)
    sb, sa = butter(2, cutoff_hz, fs=rate_hz)
    assert b == pytest.approx(sb, rel=1e-12, abs=1e-15)
    assert a == pytest.approx(sa, rel=1e-12, abs=1e-15)


def test_a_constant_passes_from_the_first_sample():
    f = LowPass2p(RATE_HZ, CUTOFF_HZ)
    for _ in range(5):
        assert f.apply((0.1, -0.2, 0.3)) == pytest.approx((0.1, -0.2, 0.3), abs=1e-15)


@pytest.mark.parametrize("cutoff_hz", [0.0, 125.0, 300.0])
def test_a_cutoff_outside_zero_to_nyquist_is_refused(cutoff_hz):
    with pytest.raises(ValueError, match="cutoff"):
        LowPass2p(RATE_HZ, cutoff_hz)
