# ekf_kernels.py - the EKF's covariance arithmetic, compiled (numba, cached on disk)
"""The two loops the EKF spends its time in: the covariance prediction and the gated
fusion of a measurement group, as plain loops over arrays compiled by numba.

Measured (``python -m bench.bench_core``): numpy's per-call overhead made a 3-row GPS
velocity fusion cost about 200 us, nearly all of it in 19x19 calls; compiled, the same
arithmetic is a few microseconds. The functions are ordinary Python too: with
NUMBA_DISABLE_JIT=1 they run uncompiled (slowly; the EKF's unit tests pass so).

The autopilot runs them built ahead of time from this file (``build_kernels``, which
``make`` runs after installing; ``ekf_native`` picks the build), so that neither numba
nor LLVM loads into it. Imported here, they are numba's JIT of the same functions:
compiled at import for the one signature each declares and cached beside this file
(``__pycache__``; the first import compiles, about 2 s). That is the fallback when the
build is missing or stale, and what the tests compare the build against.
"""
from __future__ import annotations

import numpy as np
from numba import njit, types

_VEC3 = types.UniTuple(types.float64, 3)
_MAT = types.float64[:, ::1]
_VEC = types.float64[::1]

__all__ = ["error_transition", "propagate_covariance", "fuse_group"]


# Explicit signatures: compiled (or loaded from the cache) at import, never in flight; a
# call with other types is a TypeError, not a compile pause in the control loop.
@njit(types.void(_MAT, types.UniTuple(_VEC3, 3), _VEC3, _VEC3, types.float64, types.float64),
      cache=True)
def error_transition(F, R, f, w, dt, decay):
    """F <- the 19-state error dynamics' transition over dt (Sola eq. 269, first order
    in dt). R: body->world rotation (3x3 tuple), f: specific force [m/s^2], w: body
    rate, bias-corrected [rad/s], decay: the GPS-bias states' Gauss-Markov factor.

    F = I but for dp/dv = I dt, dv/dtheta = -R [f x] dt, dv/dba = -R dt,
    dtheta/dtheta = I - [w x] dt, dtheta/dbg = -I dt, and the GPS-bias decay.
    """
    n = F.shape[0]
    F[:, :] = 0.0
    for i in range(n):
        F[i, i] = 1.0
    fx, fy, fz = f
    wx, wy, wz = w
    for i in range(3):
        ri0, ri1, ri2 = R[i]
        F[i, 3 + i] = dt
        F[3 + i, 6] = -dt * (ri1 * fz - ri2 * fy)
        F[3 + i, 7] = -dt * (ri2 * fx - ri0 * fz)
        F[3 + i, 8] = -dt * (ri0 * fy - ri1 * fx)
        F[3 + i, 12] = -dt * ri0
        F[3 + i, 13] = -dt * ri1
        F[3 + i, 14] = -dt * ri2
        F[6 + i, 9 + i] = -dt
        F[15 + i, 15 + i] = decay
    F[6, 7], F[6, 8], F[7, 8] = dt * wz, -dt * wy, dt * wx
    F[7, 6], F[8, 6], F[8, 7] = -dt * wz, dt * wy, -dt * wx


@njit(types.void(_MAT, types.UniTuple(_VEC3, 3), _VEC3, _VEC3, types.float64, types.float64,
                 _VEC), cache=True)
def propagate_covariance(P, R, f, w, dt, decay, q_diag):
    """P <- F P F' + diag(q_diag), in place, F the `error_transition` over dt."""
    n = P.shape[0]
    F = np.empty((n, n))
    error_transition(F, R, f, w, dt, decay)
    P[:, :] = F @ P @ F.T
    for i in range(n):
        P[i, i] += q_diag[i]


@njit(types.Tuple((types.boolean, types.float64, types.float64))(
    _MAT, _VEC, types.int64[:, ::1], _MAT, _VEC, _VEC, types.float64), cache=True)
def fuse_group(P, dx, idx, val, y, r, gate2):
    """Gate rows on the prior, then fuse them one scalar after the other, in place.

    Row k measures sum_j val[k, j] * x[idx[k, j]] (every row as long), innovation
    y[k], noise variance r[k] (independent rows). The group is refused whole when one
    row's y^2 / (gate2 (h P h' + r)) exceeds 1 (or is NaN). Returns (accepted, the
    largest of those ratios, the group's NIS). dx must be zero on entry; it holds the
    error-state correction after, and P is symmetrised.
    """
    n = P.shape[0]
    m, width = idx.shape
    ratio = 0.0
    for k in range(m):
        s = r[k]
        for a in range(width):
            i = idx[k, a]
            for b in range(width):
                s += val[k, a] * val[k, b] * P[i, idx[k, b]]
        test = y[k] * y[k] / (gate2 * s)
        if test > ratio or test != test:   # a NaN stays: it refuses the group
            ratio = test
    if not ratio <= 1.0:
        return False, ratio, 0.0
    ph = np.empty(n)
    nis = 0.0
    for k in range(m):
        ph[:] = 0.0
        yk = y[k]
        for a in range(width):
            i = idx[k, a]
            c = val[k, a]
            yk -= c * dx[i]      # what the earlier rows already explained
            for row in range(n):
                ph[row] += P[row, i] * c
        s = r[k]
        for a in range(width):
            s += val[k, a] * ph[idx[k, a]]
        for row in range(n):
            g = ph[row] / s
            dx[row] += g * yk
            for col in range(n):
                P[row, col] -= g * ph[col]
        nis += yk * yk / s
    for row in range(n):          # symmetric again (rounding drifts it)
        for col in range(row + 1, n):
            v = 0.5 * (P[row, col] + P[col, row])
            P[row, col] = v
            P[col, row] = v
    return True, ratio, nis
