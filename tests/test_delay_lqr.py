"""The LQR redesigned for a late loop (autopilot.control.delay_lqr, delay_adaptation).

The reference is the sampled linear plant itself: the hover model with the motor lag,
zero-order hold over one 4 ms frame (scipy), driven by the controller class as the
flight core drives it, with its commands applied `d` frames late. A loop that keeps
control brings a 0.2 rad roll error and a 0.3 m position error back to nothing; one
that does not grows them (the linear model then says nothing of the real vehicle,
only that it is lost).
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np
import pytest

from autopilot.control.config import load_controller
from autopilot.control.delay_adaptation import SHRINK_FRAMES, WINDOW, DelayAdaptation
from autopilot.control.delay_lqr import (RADIUS_LIMIT, DelayedLqrController, _sampled_plant,
                                         delay_frames, design_for_delay, loop_radius)
from autopilot.control.law import design_controller
from autopilot.messages import Setpoint
from autopilot.vehicle.params import load_vehicle

VEHICLE = load_vehicle()
CONFIG = load_controller()
PHI, GAMMA = _sampled_plant(VEHICLE, CONFIG.rate_hz)
PAPER_K = np.hstack([design_controller(VEHICLE, CONFIG)[0].K, np.zeros((4, 4))])
HOVER = Setpoint(0.0, np.zeros(12), np.zeros(4))   # deviations: the reference is 0


def fly_linear(law, true_frames: int, frames: int = 2500, every: int = 1) -> np.ndarray:
    """|error| over `frames` of the sampled plant [e, w] flown by `law` (a
    DelayedLqrController, or a 4x16 gain on [e, w] for the paper's law), its commands
    applied `true_frames` late; controlled every `every` frames, the command held
    between (a burst's skipped frames)."""
    z = np.zeros(16)
    z[0], z[6] = 0.3, 0.2                   # 0.3 m east, 0.2 rad roll
    pending = deque([np.zeros(4)] * true_frames)
    u = np.zeros(4)
    norms = []
    for k in range(frames):
        if k % every == 0:
            if isinstance(law, np.ndarray):
                u = -law @ z
            else:
                u = law.update(z[:12].copy(), HOVER, k)
                law.sent(u, HOVER)
        pending.append(u)
        applied = pending.popleft()
        z = PHI @ z + GAMMA @ applied
        norms.append(np.linalg.norm(z[:12]))
    return np.array(norms)


def test_the_papers_gain_is_stable_on_time_and_lost_one_frame_late():
    # GIVEN the paper's K with the 20 ms motor lag, sampled at 250 Hz
    radii = [loop_radius(PHI, GAMMA, PAPER_K, 0, d) for d in range(4)]
    # THEN its loop is stable with no delay and unstable with 4 ms of it
    assert radii[0] < 1.0 < radii[1] < radii[2]
    # AND flown, the errors die out on time and grow one frame late
    assert fly_linear(PAPER_K, 0)[-1] < 1e-3
    assert fly_linear(PAPER_K, 1, frames=500)[-1] > 10.0


@pytest.mark.parametrize("lo, hi", [(1, 1), (2, 3), (10, 13)])
def test_a_design_keeps_control_at_every_delay_it_was_checked_at(lo, hi):
    # GIVEN a design for delays measured between lo and hi frames
    design = design_for_delay(VEHICLE, CONFIG, lo, hi)
    assert design.robust and design.checked_frames == (max(0, lo - 1), hi + 1)
    for true in range(design.checked_frames[0], design.checked_frames[1] + 1):
        # WHEN flown with its commands `true` frames late THEN the errors die out
        radius = loop_radius(PHI, GAMMA, design.K, design.delay_frames, true)
        assert radius < RADIUS_LIMIT, (true, radius)
        norms = fly_linear(DelayedLqrController(design), true)
        assert norms[-1] < 1e-2 * norms[0], (true, norms[-1])
    print(f"delay {lo}..{hi} frames: designed for {design.delay_frames}, R x{design.r_scale:g}"
          f", worst radius {design.worst_radius:.4f}")


def test_a_short_delay_needs_no_slower_loop_and_a_long_jittered_one_does():
    assert design_for_delay(VEHICLE, CONFIG, 2, 3).r_scale == 1.0
    assert design_for_delay(VEHICLE, CONFIG, 10, 13).r_scale > 1.0


def test_frames_a_burst_skipped_enter_the_model_as_the_held_command():
    # GIVEN a design for 10..13 frames, controlled only every third frame (bursts)
    design = design_for_delay(VEHICLE, CONFIG, 10, 13)
    norms = fly_linear(DelayedLqrController(design), 12, every=3)
    # THEN it still keeps control
    assert norms[-1] < 1e-2 * norms[0]


def test_reset_forgets_what_was_sent():
    law = DelayedLqrController(design_for_delay(VEHICLE, CONFIG, 3, 3))
    x = np.zeros(12)
    x[6] = 0.2
    first = law.update(x, HOVER, 0)
    law.sent(first, HOVER)
    assert not np.allclose(law.update(x, HOVER, 1), first)   # the queue counts
    law.reset()
    assert np.allclose(law.update(x, HOVER, 5), first)


def test_a_delay_in_frames_is_rounded_to_the_frame():
    assert [delay_frames(s, 250.0) for s in (0.0, 0.0039999, 0.004, 0.044, -0.001)] == \
        [0, 1, 1, 11, 0]


def wait_design(adapt: DelayAdaptation, timeout_s: float = 120.0):
    # The worker's spawn and imports took 4-5 s on an idle machine: the deadline only
    # catches a design that never comes, it does not time one
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = adapt.poll()
        if got is not False:
            return got
        time.sleep(0.005)
    raise AssertionError("no design came")


def test_the_adaptation_widens_at_once_narrows_late_and_never_returns_to_the_paper():
    adapt = DelayAdaptation(VEHICLE, CONFIG)
    # GIVEN no delay measured THEN nothing changes (the paper's K is flown)
    assert adapt.poll() is False
    adapt.add([0.0] * 10)
    assert adapt.poll() is False and adapt.range_frames == (0, 0)
    # WHEN delays of 40..48 ms come THEN a design for 10..12 frames follows
    adapt.add([0.040, 0.048])
    design = wait_design(adapt)
    assert adapt.range_frames == (0, 12) and design.checked_frames == (0, 13)
    # WHEN the window fills with 40..48 ms only THEN it narrows to them
    adapt.add([0.040, 0.044, 0.048] * (WINDOW // 3 + 1))
    assert wait_design(adapt).checked_frames == (9, 13) and adapt.range_frames == (10, 12)
    # a spread one frame narrower is kept (no flapping) ...
    adapt.add([0.044] * WINDOW)
    assert adapt.poll() is False
    adapt.add([0.044, 0.048] * WINDOW)
    assert adapt.poll() is False and SHRINK_FRAMES == 2
    # AND a link with no delay any more keeps a design for 0..1 frames: once late, a
    # real-time loop is late again (the paper's K is lost one frame late)
    adapt.add([0.0] * WINDOW)
    assert wait_design(adapt).checked_frames == (0, 2) and adapt.range_frames == (0, 1)
    # while a loop never late (lockstep) keeps the paper's K
    never = DelayAdaptation(VEHICLE, CONFIG)
    never.add([0.0] * WINDOW)
    assert never.poll() is False and never.range_frames == (0, 0)


def test_a_loop_one_frame_late_gets_its_design_at_once_without_the_worker():
    # GIVEN a fresh adaptation (the 0..1 frame design is made at construction)
    adapt = DelayAdaptation(VEHICLE, CONFIG)
    # WHEN the first delay measured is one frame (a real-time start's first cycles)
    adapt.add([0.004])
    design = adapt.poll()
    # THEN that very poll flies the design for 0..1 frames, and no worker was started
    # (its spawn and imports took 4-5 s, and arming waited for them)
    assert design is not False and design.checked_frames == (0, 2)
    assert adapt.range_frames == (0, 1) and adapt._pool is None
    assert adapt.unfit() is None
    # AND after a parameter change it is not reused: the worker designs for the new one
    adapt.configure(VEHICLE, CONFIG)
    adapt.add([0.004])
    assert adapt.poll() is False and adapt.designing
    assert wait_design(adapt).checked_frames == (0, 2)
    adapt.close()


def test_a_new_design_takes_over_what_the_last_one_sent():
    # GIVEN two designs for 6 frames (one checked at 5..7, one at 3..9: another R, another
    # K), and a controller of the first that sent 8 commands
    first, second = design_for_delay(VEHICLE, CONFIG, 6, 6), design_for_delay(VEHICLE, CONFIG, 4, 8)
    assert first.delay_frames == second.delay_frames == 6 and first.r_scale != second.r_scale
    flown, fresh = DelayedLqrController(first), DelayedLqrController(second)
    x = np.zeros(12)
    for k in range(8):
        x[6] = 0.01 * k
        u = flown.update(x, HOVER, k)
        flown.sent(u, HOVER)
        fresh.update(x, HOVER, k)
        fresh.sent(u, HOVER)      # the second saw the same commands go out
    # WHEN the second design follows the first THEN it commands what it would have had it
    # flown all along (the queue and the motors' model carried over)
    follower = DelayedLqrController(second, follows=flown)
    np.testing.assert_array_equal(follower.update(x, HOVER, 9), fresh.update(x, HOVER, 9))
    assert not np.allclose(DelayedLqrController(second).update(x, HOVER, 9),
                           fresh.update(x, HOVER, 9))


def test_a_delay_beyond_the_longest_designed_for_is_never_called_robust():
    design = design_for_delay(VEHICLE, CONFIG, 40, 50)
    assert not design.robust and design.delay_frames == 25 and design.checked_frames == (25, 50)
    assert loop_radius(PHI, GAMMA, design.K, 25, 50) > 1.0
