# control_native.py - the control frame's kernels as this process runs them
"""``tracking_error``, ``law_command``, ``mix`` and ``thrust_attitude_rates`` of
``control_kernels``, as ``autopilot.native`` loads them; ``BUILD`` says which build, and
why when it is the JIT."""
from __future__ import annotations

from autopilot import native

__all__ = ["tracking_error", "law_command", "mix", "thrust_attitude_rates", "BUILD"]

_kernels, BUILD = native.load(native.CONTROL)
tracking_error = _kernels.tracking_error
law_command = _kernels.law_command
mix = _kernels.mix
thrust_attitude_rates = _kernels.thrust_attitude_rates
