# build_kernels.py - compile the project's numba kernels ahead of time into extension modules
"""``python -m autopilot.build_kernels [--out DIR]``: every set of ``autopilot.native``
(the EKF's covariance kernels, the control frame's) compiled once by ``numba.pycc`` into
a plain extension module beside its source (``_ekf_kernels_aot``,
``_control_kernels_aot``): the same functions and signatures numba compiles just in time.

Why: loading even one cached JIT kernel starts numba and LLVM in the process, about
115 MB of resident memory and 0.6 s of the start (measured: ``bench.bench_footprint``).
The extension modules need neither at run time; their kernels run as fast as the JIT's
(``bench.bench_core``). ``autopilot.native`` loads them, and falls back to the JIT for a
set whose module is missing or was built from another source (its ``source_digest``).

It needs a C compiler and Python's headers (``make`` runs it after installing, on the
machine that flies: the modules are built for that CPU and interpreter). Without them it
says so and exits 0: the JIT still flies, with the memory it costs. ``numba.pycc`` is
pending deprecation in numba (since 0.57; the pinned 0.68.1 has it).
"""
from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from pathlib import Path

from autopilot.native import SETS, KernelSet

__all__ = ["build"]


def build(kernels: KernelSet, out_dir: Path | None = None) -> Path:
    """Compile the set into `out_dir` (default: beside its source); the path written."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # pycc's pending-deprecation notice
        from numba.pycc import CC

    source = importlib.import_module(kernels.source)
    cc = CC(kernels.built_name)
    cc.output_dir = str(out_dir or kernels.source_path.parent)
    cc.verbose = False
    for name in kernels.kernels:
        jitted = getattr(source, name)
        cc.export(name, jitted.nopython_signatures[0])(jitted.py_func)
    digest = kernels.source_digest()

    def built_from() -> int:
        return digest           # a constant in the compiled code

    cc.export("source_digest", "int64()")(built_from)
    cc.compile()
    return Path(cc.output_dir) / Path(cc.output_file).name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the modules (default: beside each source)")
    args = parser.parse_args(argv)
    for kernels in SETS:
        try:
            path = build(kernels, args.out)
        except Exception as exc:   # no compiler, no headers: the JIT flies instead
            print(f"build_kernels: {kernels.built_name} not built ({type(exc).__name__}: "
                  f"{exc}); its kernels will run on numba's JIT (about 115 MB more "
                  "resident memory)", file=sys.stderr)
            continue
        print(f"build_kernels: wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
