"""The EKF's kernels compiled ahead of time against numba's JIT of the same source, and
the loader that picks one (``autopilot.estimation.build_kernels``, ``ekf_native``)."""
from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest

from autopilot.estimation import build_kernels, ekf_kernels, ekf_native
from tests.stack import PROJECT, free_udp_port

needs_compiler = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                                    reason="no C compiler: the JIT flies (build_kernels)")


def _inputs(seed: int):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(19, 19))
    p = a @ a.T + 19.0 * np.eye(19)
    angle = rng.uniform(-1.0, 1.0)
    c, s = np.cos(angle), np.sin(angle)
    rot = ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))
    return p, rot, tuple(rng.normal(size=3) + (0, 0, 9.8)), tuple(rng.normal(size=3) * 0.1)


def _run_kernels(kernels, seed: int):
    """P after a prediction and then a GPS-like group fused, and what the fusion said."""
    p, rot, f, w = _inputs(seed)
    kernels.propagate_covariance(p, rot, f, w, 0.004, 0.999, np.full(19, 1e-4))
    dx = np.zeros(19)
    idx = np.array([[0, 15], [1, 16], [2, 17]], dtype=np.int64)
    said = kernels.fuse_group(p, dx, idx, np.ones((3, 2)), np.array([0.3, -0.2, 0.1]),
                              np.full(3, 0.25), 25.0)
    return p, dx, said


@needs_compiler
def test_the_built_kernels_compute_what_the_jit_computes(tmp_path, monkeypatch):
    # GIVEN the kernels built ahead of time into a fresh folder
    path = build_kernels.build(tmp_path)
    assert path.exists()
    monkeypatch.syspath_prepend(str(tmp_path))
    built = importlib.import_module(build_kernels.MODULE_NAME)
    try:
        # THEN it records the source it was built from, and numba's JIT of the same
        # functions gives the same numbers to the last bit
        assert built.source_digest() == build_kernels.source_digest()
        for seed in range(3):
            p_aot, dx_aot, said_aot = _run_kernels(built, seed)
            p_jit, dx_jit, said_jit = _run_kernels(ekf_kernels, seed)
            assert said_aot == said_jit and said_aot[0]
            np.testing.assert_array_equal(p_aot, p_jit)
            np.testing.assert_array_equal(dx_aot, dx_jit)
    finally:
        sys.modules.pop(build_kernels.MODULE_NAME, None)


def test_a_module_built_from_other_source_is_not_flown(tmp_path, monkeypatch):
    # GIVEN a module of that name built from another ekf_kernels.py (its digest differs)
    (tmp_path / "stale_kernels.py").write_text(
        "def source_digest():\n    return -1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    # WHEN it is loaded THEN the JIT of this source flies, and says why
    kernels, build = ekf_native.load("stale_kernels")
    assert kernels is ekf_kernels
    assert "built from another ekf_kernels.py" in build
    # AND a module that is not there at all is the JIT as well
    kernels, build = ekf_native.load("autopilot.estimation._no_such_kernels")
    assert kernels is ekf_kernels and "not built" in build


@needs_compiler
def test_the_installed_build_is_the_one_flown():
    # make builds the module beside the source after installing: this interpreter runs it
    assert ekf_native.BUILD == ekf_native.AHEAD_OF_TIME
    assert ekf_native.fuse_group is not ekf_kernels.fuse_group


#: python -m autopilot with the built module hidden (an import of it fails, as when it
#: was never built), or not
_START = """
import runpy, sys
if sys.argv.pop(1) == "hide":
    sys.modules["autopilot.estimation." + {name!r}] = None
runpy.run_module("autopilot", run_name="__main__", alter_sys=True)
"""


def _start_line(tmp_path, hide: bool) -> str:
    """What the autopilot writes to stderr up to its start line (links open), then stopped."""
    args = [sys.executable, "-c", _START.format(name=build_kernels.MODULE_NAME),
            "hide" if hide else "keep", "--params", str(tmp_path / "params.txt"),
            "--sim", f"udp:127.0.0.1:{free_udp_port()}",
            "--gcs", f"udpout:127.0.0.1:{free_udp_port()}"]
    proc = subprocess.Popen(args, cwd=PROJECT, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "XDG_STATE_HOME": str(tmp_path)})
    # A start that never writes its start line is killed (stderr then ends), not waited
    # on forever: a failure bound, not a timing the test relies on
    guard = threading.Timer(120.0, proc.kill)
    guard.start()
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line)
            if line.startswith("autopilot: system"):
                break
    finally:
        guard.cancel()
        proc.terminate()
        proc.wait(timeout=30)
    return "".join(lines)


@needs_compiler
def test_the_autopilot_says_when_its_kernels_run_on_the_jit(tmp_path):
    # GIVEN the built kernels hidden from a start WHEN the autopilot starts
    said = _start_line(tmp_path / "hidden", hide=True)
    # THEN before its start line it warns that the EKF runs on the JIT, and why
    assert "autopilot: warning: the EKF's kernels run on numba JIT (" \
           f"{build_kernels.MODULE_NAME} not built" in said
    assert said.rstrip().splitlines()[-1].startswith("autopilot: system")
    # AND with them there it says nothing of it
    said = _start_line(tmp_path / "kept", hide=False)
    assert "kernels" not in said and "autopilot: system" in said
