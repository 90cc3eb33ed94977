"""The reference across an estimator's reset (autopilot/control/reset_blend.py): shifted
by the jump, then brought back smoothly within its speed and acceleration limits."""
import numpy as np
import pytest

from autopilot.control.reset_blend import MAX_ACCEL_M_S2, MAX_SPEED_M_S, ResetBlend
from autopilot.control.trajectory import FlatOutput

DT = 0.004     # the flight core's frame [s]


def moving(t):
    """A reference flying East at 3 m/s at 5 m height."""
    return FlatOutput(np.array([3.0 * t, 0.0, 5.0]), np.array([3.0, 0.0, 0.0]),
                      np.zeros(3), np.zeros(3))


def shifts(blend, t0, seconds, ref=moving):
    """(times, shift of position, of velocity, of acceleration) the blend adds."""
    ts = t0 + np.arange(0.0, seconds, DT)
    out = [blend.apply(t, ref(t)) for t in ts]
    return (ts, np.array([o.position_m - ref(t).position_m for o, t in zip(out, ts)]),
            np.array([o.velocity_m_s - ref(t).velocity_m_s for o, t in zip(out, ts)]),
            np.array([o.acceleration_m_s2 - ref(t).acceleration_m_s2 for o, t in zip(out, ts)]))


@pytest.mark.parametrize("delta", [(0.0, 20.0, 0.0), (0.3, -0.4, 0.0), (0.0, 0.0, -3.0)])
def test_the_shift_starts_at_the_jump_and_returns_within_the_limits(delta):
    # GIVEN the estimate jumped by `delta` at t = 10 s
    blend = ResetBlend()
    blend.start(10.0, delta)
    ts, dp, dv, da = shifts(blend, 10.0, 40.0)
    # THEN at the reset the reference moved with the estimate (no step in the error) and
    # its velocity and acceleration did not move (no step in the law's answer)
    np.testing.assert_allclose(dp[0], delta, atol=1e-12)
    np.testing.assert_allclose(dv[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(da[0], 0.0, atol=1e-12)
    # AND the shift's rates are its derivatives (finite differences)
    np.testing.assert_allclose(np.gradient(dp, DT, axis=0)[1:-1], dv[1:-1], atol=1e-3)
    np.testing.assert_allclose(np.gradient(dv, DT, axis=0)[1:-1], da[1:-1], atol=1e-2)
    # AND it never goes faster than MAX_SPEED_M_S nor accelerates more than MAX_ACCEL_M_S2;
    # a long jump is speed-bound (20 m: T = 15/8 x 20 / 2 = 18.75 s at exactly 2 m/s)
    speed = np.linalg.norm(dv, axis=1)
    assert speed.max() <= MAX_SPEED_M_S + 1e-9
    assert np.linalg.norm(da, axis=1).max() <= MAX_ACCEL_M_S2 + 1e-9
    if np.linalg.norm(delta) == 20.0:
        assert speed.max() == pytest.approx(MAX_SPEED_M_S, rel=1e-4)
    # AND it ends at zero, and then leaves the reference as it is
    done = ts[np.all(np.abs(dp) < 1e-12, axis=1)][0]
    assert not blend.active and done < 10.0 + 18.75 + DT
    np.testing.assert_array_equal(blend.apply(60.0, moving(60.0)).position_m,
                                  moving(60.0).position_m)


def test_a_second_reset_adds_its_own_shift_without_a_step_in_velocity():
    # GIVEN a 20 m reset at 10 s, WHEN a second one (-20 m, back) comes at 15 s
    blend = ResetBlend()
    blend.start(10.0, (0.0, 20.0, 0.0))
    before = blend.apply(15.0 - DT, moving(15.0 - DT))
    blend.start(15.0, (0.0, -20.0, 0.0))
    after = blend.apply(15.0, moving(15.0))
    # THEN the reference moves with the second jump, and its velocity goes on as it was
    # (one frame's change: the first blend's acceleration x 4 ms)
    assert after.position_m[1] - before.position_m[1] == pytest.approx(-20.0, abs=0.01)
    assert np.abs(after.velocity_m_s - before.velocity_m_s).max() < MAX_ACCEL_M_S2 * DT * 1.01
    # AND both come back to zero
    _, dp, _, _ = shifts(blend, 15.0, 40.0)
    np.testing.assert_allclose(dp[-1], 0.0, atol=1e-12)


def test_a_reference_that_follows_the_estimate_horizontally_takes_the_height_shift_only():
    blend = ResetBlend()
    blend.start(0.0, (5.0, 5.0, -1.0))
    out = blend.apply(0.0, moving(0.0), horizontal=False)
    np.testing.assert_allclose(out.position_m - moving(0.0).position_m, (0.0, 0.0, -1.0))
    blend.clear()
    assert not blend.active and blend.apply(1.0, moving(1.0)) is not None
