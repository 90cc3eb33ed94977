# build_kernels.py - compile the EKF's kernels ahead of time into an extension module
"""``python -m autopilot.estimation.build_kernels [--out DIR]``: the kernels of
``ekf_kernels`` (the same functions and signatures numba compiles just in time) compiled
once by ``numba.pycc`` into ``_ekf_kernels_aot``, a plain extension module.

Why: loading even one cached JIT kernel starts numba and LLVM in the process, about
115 MB of resident memory and 0.6 s of the start (measured: ``bench.bench_footprint``).
The extension module needs neither at run time; its kernels run as fast as the JIT's
(``bench.bench_core``). ``ekf_native`` loads it, and falls back to the JIT when it is
missing or was built from another ``ekf_kernels.py`` (its ``source_digest``).

It needs a C compiler and Python's headers (``make`` runs it after installing, on the
machine that flies: the module is built for that CPU and interpreter). Without them it
says so and exits 0: the JIT still flies, with the memory it costs. ``numba.pycc`` is
pending deprecation in numba (since 0.57; the pinned 0.68.1 has it).
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import warnings
from pathlib import Path

__all__ = ["MODULE_NAME", "KERNELS", "source_digest", "build"]

MODULE_NAME = "_ekf_kernels_aot"
KERNELS = ("error_transition", "propagate_covariance", "fuse_group")
_SOURCE = Path(__file__).with_name("ekf_kernels.py")


def source_digest() -> int:
    """The first 60 bits of ekf_kernels.py's SHA-256: what the built module was built from."""
    return int(hashlib.sha256(_SOURCE.read_bytes()).hexdigest()[:15], 16)


def build(out_dir: Path) -> Path:
    """Compile the kernels into `out_dir`; the path of the extension module written."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # pycc's pending-deprecation notice
        from numba.pycc import CC

    from autopilot.estimation import ekf_kernels

    cc = CC(MODULE_NAME)
    cc.output_dir = str(out_dir)
    cc.verbose = False
    for name in KERNELS:
        jitted = getattr(ekf_kernels, name)
        cc.export(name, jitted.nopython_signatures[0])(jitted.py_func)
    digest = source_digest()

    def built_from() -> int:
        return digest           # a constant in the compiled code

    cc.export("source_digest", "int64()")(built_from)
    cc.compile()
    return Path(cc.output_dir) / Path(cc.output_file).name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent,
                        help="folder for the module (default: beside ekf_kernels.py)")
    args = parser.parse_args(argv)
    try:
        path = build(args.out)
    except Exception as exc:   # no compiler, no headers: the JIT flies instead
        print(f"build_kernels: not built ({type(exc).__name__}: {exc}); the EKF's kernels "
              "will run on numba's JIT (about 115 MB more resident memory)", file=sys.stderr)
        return 0
    print(f"build_kernels: wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
