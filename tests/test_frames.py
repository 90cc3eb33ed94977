# test_frames.py - the ENU/FLU <-> NED/FRD boundary: signs pinned, quaternions checked by matrices
"""frames.py: vector swaps, Euler conversions and the attitude quaternion conversion."""
import math

import numpy as np
import pytest

from autopilot.vehicle.frames import (enu_to_ned, euler_enu_flu_to_ned_frd, euler_to_quat,
                                      flu_to_frd, frd_to_flu, ned_to_enu,
                                      quat_enu_flu_to_ned_frd, quat_ned_frd_to_enu_flu,
                                      quat_to_euler, quat_to_rotation)

# World ENU -> NED and body FLU -> FRD as matrices, written out independently of frames.py.
P_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
P_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def _random_quats(n=50, seed=1):
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    return [tuple(v / np.linalg.norm(v)) for v in q]


def test_vector_swaps_pin_the_signs():
    # GIVEN an ENU vector pointing East, North and Up, and a FLU vector forward, left, up
    # WHEN converted to NED / FRD
    # THEN North comes first, East second, Down = -Up; right = -left, down = -up
    assert enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert flu_to_frd((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)
    assert ned_to_enu(enu_to_ned((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)
    assert frd_to_flu(flu_to_frd((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)


@pytest.mark.parametrize("q", _random_quats())
def test_quaternion_conversion_matches_the_frame_matrices(q):
    # GIVEN a random attitude body FLU -> world ENU
    # WHEN converted to body FRD -> world NED
    # THEN its rotation matrix is P_ned_enu R P_flu_frd, and it stays a unit quaternion
    r_enu = np.array(quat_to_rotation(q))
    q_ned = quat_enu_flu_to_ned_frd(q)
    r_ned = np.array(quat_to_rotation(q_ned))
    np.testing.assert_allclose(r_ned, P_NED_ENU @ r_enu @ P_FLU_FRD, atol=1e-12)
    assert math.isclose(sum(c * c for c in q_ned), 1.0, rel_tol=1e-12)


@pytest.mark.parametrize("q", _random_quats(10, seed=2))
def test_quaternion_conversion_round_trips_exactly(q):
    # GIVEN a random attitude
    # WHEN converted to NED/FRD and back
    # THEN the same quaternion comes back (the map is its own inverse)
    back = quat_ned_frd_to_enu_flu(quat_enu_flu_to_ned_frd(q))
    np.testing.assert_allclose(back, q, atol=1e-15)


@pytest.mark.parametrize("q", _random_quats(10, seed=3))
def test_a_body_vector_lands_on_the_same_world_vector(q):
    # GIVEN a body vector v in FLU and an attitude q
    # WHEN rotated into the world in ENU, and separately converted to FRD and rotated in NED
    # THEN the two world vectors are the same physical vector
    v = (0.3, -1.2, 2.5)
    world_enu = np.array(quat_to_rotation(q)) @ np.array(v)
    world_ned = np.array(quat_to_rotation(quat_enu_flu_to_ned_frd(q))) @ np.array(flu_to_frd(v))
    np.testing.assert_allclose(world_ned, enu_to_ned(tuple(world_enu)), atol=1e-12)


@pytest.mark.parametrize("yaw_enu_deg, yaw_ned_deg", [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0),
                                                       (-90.0, 180.0), (30.0, 60.0)])
def test_level_heading_maps_to_mavlink_yaw(yaw_enu_deg, yaw_ned_deg):
    # GIVEN a level vehicle with a paper yaw (counter-clockwise from East)
    # WHEN its quaternion is converted
    # THEN the MAVLink yaw is clockwise from North: facing East is +90 deg, North is 0
    q_ned = quat_enu_flu_to_ned_frd(euler_to_quat(0.0, 0.0, math.radians(yaw_enu_deg)))
    roll, pitch, yaw = quat_to_euler(q_ned)
    assert roll == pytest.approx(0.0, abs=1e-12)
    assert pitch == pytest.approx(0.0, abs=1e-12)
    assert abs(math.remainder(yaw - math.radians(yaw_ned_deg), 2 * math.pi)) < 1e-12


@pytest.mark.parametrize("roll, pitch, yaw", [(0.0, -0.2, 0.0), (0.3, 0.0, 0.0),
                                              (0.1, -0.2, 1.0), (-0.4, 0.3, -2.5)])
def test_quaternion_and_euler_conversions_agree(roll, pitch, yaw):
    # GIVEN paper Euler angles (a FLU pitch of -0.2 is nose up)
    # WHEN converted through the quaternion, and through the Euler conversion
    # THEN both give the same MAVLink angles; nose up is a positive MAVLink pitch
    q_ned = quat_enu_flu_to_ned_frd(euler_to_quat(roll, pitch, yaw))
    via_quat = quat_to_euler(q_ned)
    via_euler = euler_enu_flu_to_ned_frd(roll, pitch, yaw)
    np.testing.assert_allclose(via_quat[:2], via_euler[:2], atol=1e-12)
    assert abs(math.remainder(via_quat[2] - via_euler[2], 2 * math.pi)) < 1e-12
    assert math.copysign(1.0, via_quat[1]) == (-math.copysign(1.0, pitch) if pitch else 1.0)
