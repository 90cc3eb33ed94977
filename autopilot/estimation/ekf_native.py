# ekf_native.py - the EKF's kernels as this process runs them: built ahead of time, or JIT
"""``error_transition``, ``propagate_covariance`` and ``fuse_group`` of ``ekf_kernels``,
from the extension module ``build_kernels`` compiled when it is there and was built from
this ``ekf_kernels.py``; else numba's JIT of the same functions (numba, LLVM and its
on-disk cache then load into the process: about 115 MB more, ``build_kernels``).

``BUILD`` says which one this process runs, and why when it is the JIT.
"""
from __future__ import annotations

import importlib

from autopilot.estimation.build_kernels import MODULE_NAME, source_digest

__all__ = ["error_transition", "propagate_covariance", "fuse_group", "BUILD", "load"]

AHEAD_OF_TIME = "ahead-of-time"


def load(module: str = f"autopilot.estimation.{MODULE_NAME}"):
    """(the kernels' namespace, how they were compiled) for the built `module`."""
    try:
        built = importlib.import_module(module)
    except ImportError:
        reason = "not built"
    else:
        if built.source_digest() == source_digest():
            return built, AHEAD_OF_TIME
        reason = "built from another ekf_kernels.py"
    from autopilot.estimation import ekf_kernels
    return ekf_kernels, (f"numba JIT ({MODULE_NAME} {reason}: "
                         "python -m autopilot.estimation.build_kernels)")


_kernels, BUILD = load()
error_transition = _kernels.error_transition
propagate_covariance = _kernels.propagate_covariance
fuse_group = _kernels.fuse_group
