# flatness.py - differential-flatness feedforward: flat outputs -> X_ref, u_ff
"""Thrust, attitude and body rates that a reference (position, yaw and derivatives) implies.

Pure functions of plain floats (a 4 ms control cycle calls them once). Frames as in the
paper: world ENU, body FLU, ZYX Euler angles R = Rz(psi) Ry(theta) Rx(phi).

The motors must supply t = m (a + g e_z) + drag v (the airframe's linear drag is
F = -drag v). Then T = |t| and z_b = t / T. With x_c = [cos psi, sin psi, 0] and
y_c = [-sin psi, cos psi, 0], the body axes are x_b = normalize(y_c x z_b),
y_b = z_b x x_b (Mellinger & Kumar's construction). That is exactly the ZYX frame with
yaw psi: in R = Rz Ry Rx the body x axis cos(theta) x_c - sin(theta) e_z stays in the
vertical plane of the heading, so x_b . y_c = 0. (The other choice,
y_b = normalize(z_b x x_c), keeps y_b . x_c = 0 instead, which is the ZXY frame: its
ZYX yaw is not psi once the vehicle both rolls and pitches.)
Body rates follow from the jerk (Mellinger & Kumar, ICRA 2011):
dz_b/dt = h = (dt/dt - (z_b . dt/dt) z_b) / T with dt/dt = m j + drag a, and since
dz_b/dt = q x_b - p y_b in FLU, p = -h . y_b and q = h . x_b. For r we use the exact
ZYX relation r = (psi_dot (x_b . x_c) + q (z_b . y_c)) / (y_b . y_c), y_c = [-sin psi,
cos psi, 0], i.e. r = psi_dot cos(theta) cos(phi) - theta_dot sin(phi); Mellinger's
r = psi_dot (z_w . z_b) drops the theta_dot sin(phi) term, which on the paper's circle
would be an error of a few mrad/s.

Torque feedforward is zero. It is tau = I w_dot + w x (I w) (plus the rotor term), and
w_dot needs the snap (4th derivative of position) and the yaw acceleration; the
segments in ``trajectory.py`` are smooth only up to jerk (snap steps at each ramp
corner), so a torque feedforward would be a train of steps, and the torques on the
paper's circle are tiny (w ~ 0.03 rad/s). The LQR's angular-rate loop supplies them.

The arithmetic of ``thrust_attitude_rates`` is compiled
(``autopilot.control.control_kernels.thrust_attitude_rates``).
"""
from __future__ import annotations

import numpy as np

from autopilot.control.control_native import thrust_attitude_rates as _thrust_attitude_rates
from autopilot.control.trajectory import FlatOutput
from autopilot.messages import Setpoint
from autopilot.vehicle.frames import wrap_pi
from autopilot.vehicle.params import VehicleParams

__all__ = ["thrust_attitude_rates", "setpoint_from_flat"]

Vec3 = tuple[float, float, float]


def thrust_attitude_rates(flat: FlatOutput, params: VehicleParams,
                          disturbance_m_s2: Vec3 = (0.0, 0.0, 0.0)) -> tuple[float, Vec3, Vec3]:
    """(T [N], (phi, theta, psi) [rad], (p, q, r) [rad/s, body FLU]) that `flat` implies.

    disturbance_m_s2: an acceleration the world adds [m/s^2, ENU] (a disturbance
    observer's estimate, held constant): the motors supply the reference's acceleration
    less it. psi is the reference yaw wrapped to (-pi, pi]. In free fall (T = 0) the
    attitude is undefined; it is then level at the reference yaw with zero roll and
    pitch rates.
    """
    # Unpacked into exact tuples of floats here: the built kernel checks nothing, and a
    # list or a tuple of another length is memory it misreads (it crashed the process)
    vx, vy, vz = flat.velocity_m_s.tolist()
    ax, ay, az = flat.acceleration_m_s2.tolist()
    jx, jy, jz = flat.jerk_m_s3.tolist()
    dx, dy, dz = disturbance_m_s2
    return _thrust_attitude_rates(
        (vx, vy, vz), (ax, ay, az), (jx, jy, jz), (float(dx), float(dy), float(dz)),
        float(flat.yaw_rad), float(flat.yaw_rate_rad_s),
        (float(params.mass_kg), float(params.gravity_m_s2), float(params.drag_n_per_m_s)))


def setpoint_from_flat(flat: FlatOutput, params: VehicleParams, *, time_s: float,
                       attitude_ff: bool = True, thrust_ff: bool = True,
                       disturbance_m_s2: Vec3 = (0.0, 0.0, 0.0)) -> Setpoint:
    """The controller's Setpoint (X_ref, u_ff) for the reference `flat` at `time_s` [s],
    with `disturbance_m_s2` cancelled (``thrust_attitude_rates``).

    X_ref = [position, velocity, phi, theta, psi, p, q, r]. attitude_ff=False gives the
    paper's reference: position, velocity and yaw only (phi = theta = 0, p = q = r = 0).
    u_ff = [T, 0, 0, 0] with thrust_ff, else the hover thrust [m g, 0, 0, 0]; the
    torque feedforward is always zero (see the module docstring).
    """
    px, py, pz = flat.position_m.tolist()
    vx, vy, vz = flat.velocity_m_s.tolist()
    if attitude_ff or thrust_ff:
        thrust, (phi, theta, psi), (p, q, r) = thrust_attitude_rates(flat, params,
                                                                     disturbance_m_s2)
    if not attitude_ff:
        phi, theta, psi, p, q, r = 0.0, 0.0, wrap_pi(flat.yaw_rad), 0.0, 0.0, 0.0
    u_ff = np.array((thrust if thrust_ff else params.hover_thrust_n, 0.0, 0.0, 0.0))
    return Setpoint(time_s, np.array((px, py, pz, vx, vy, vz, phi, theta, psi, p, q, r)), u_ff)
