# native.py - which build of a set of numba kernels this process runs: ahead of time, or JIT
"""The project's compiled kernels come in sets, one per source module (the EKF's, the
control frame's). Each set is built ahead of time into an extension module beside its
source (``autopilot.build_kernels``, which ``make`` runs after installing); `load` gives
that module when it is there and was built from the source as it is now (a digest of the
file compiled into it), else numba's JIT of the same functions (numba, LLVM and its
on-disk cache then load into the process: about 115 MB more).
"""
from __future__ import annotations

import hashlib
import importlib
from dataclasses import dataclass
from pathlib import Path

__all__ = ["KernelSet", "EKF", "CONTROL", "SETS", "AHEAD_OF_TIME", "load"]

AHEAD_OF_TIME = "ahead-of-time"
_PACKAGE_DIR = Path(__file__).parent


@dataclass(frozen=True)
class KernelSet:
    """source: the dotted module of the numba functions; kernels: the ones exported."""

    source: str
    kernels: tuple[str, ...]

    @property
    def built_name(self) -> str:
        """The extension module's own name: ``_<source's last part>_aot``."""
        return f"_{self.source.rpartition('.')[2]}_aot"

    @property
    def built_module(self) -> str:
        """Its dotted name, beside the source."""
        return f"{self.source.rpartition('.')[0]}.{self.built_name}"

    @property
    def source_path(self) -> Path:
        """The source file (found without importing it: that would load numba)."""
        return _PACKAGE_DIR.joinpath(*self.source.split(".")[1:]).with_suffix(".py")

    def source_digest(self) -> int:
        """The first 60 bits of the source's SHA-256: what a build was built from."""
        return int(hashlib.sha256(self.source_path.read_bytes()).hexdigest()[:15], 16)


EKF = KernelSet("autopilot.estimation.ekf_kernels",
                ("error_transition", "propagate_covariance", "fuse_group"))
CONTROL = KernelSet("autopilot.control.control_kernels",
                    ("tracking_error", "law_command", "mix", "thrust_attitude_rates"))
SETS = (EKF, CONTROL)


def load(kernels: KernelSet, module: str | None = None):
    """(the kernels' namespace, how they were compiled) for `kernels`, from the built
    `module` (default: the set's own, beside its source) or else the JIT."""
    try:
        built = importlib.import_module(module or kernels.built_module)
    except ImportError:
        reason = "not built"
    else:
        if built.source_digest() == kernels.source_digest():
            return built, AHEAD_OF_TIME
        reason = f"built from another {kernels.source_path.name}"
    jit = importlib.import_module(kernels.source)
    return jit, (f"numba JIT ({kernels.built_name} {reason}: "
                 "python -m autopilot.build_kernels)")
