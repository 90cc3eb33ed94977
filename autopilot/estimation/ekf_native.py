# ekf_native.py - the EKF's kernels as this process runs them: built ahead of time, or JIT
"""``error_transition``, ``propagate_covariance`` and ``fuse_group`` of ``ekf_kernels``,
as ``autopilot.native`` loads them; ``BUILD`` says which build, and why when it is the
JIT."""
from __future__ import annotations

from autopilot import native

__all__ = ["error_transition", "propagate_covariance", "fuse_group", "BUILD"]

_kernels, BUILD = native.load(native.EKF)
error_transition = _kernels.error_transition
propagate_covariance = _kernels.propagate_covariance
fuse_group = _kernels.fuse_group
