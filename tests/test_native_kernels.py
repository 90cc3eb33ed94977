"""The kernels compiled ahead of time against numba's JIT of the same source, and the
loader that picks one (``autopilot.build_kernels``, ``autopilot.native``), for each set:
the EKF's and the control frame's."""
from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest

from autopilot import build_kernels, native
from autopilot.control import control_kernels, control_native
from autopilot.estimation import ekf_kernels, ekf_native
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


def _run_ekf(kernels, seed: int):
    """P after a prediction and then a GPS-like group fused, and what the fusion said."""
    p, rot, f, w = _inputs(seed)
    kernels.propagate_covariance(p, rot, f, w, 0.004, 0.999, np.full(19, 1e-4))
    dx = np.zeros(19)
    idx = np.array([[0, 15], [1, 16], [2, 17]], dtype=np.int64)
    said = kernels.fuse_group(p, dx, idx, np.ones((3, 2)), np.array([0.3, -0.2, 0.1]),
                              np.full(3, 0.25), 25.0)
    return p, dx, said


def _run_control(kernels, seed: int):
    """A law command with its error, a saturated and an unsaturated mix, and a
    flatness feedforward, on random inputs (large enough that the limits act)."""
    rng = np.random.default_rng(seed)
    K = rng.normal(size=(4, 12))
    x, x_ref, u_ff, e = rng.normal(size=12) * 3.0, rng.normal(size=12), rng.normal(size=4), \
        np.empty(12)
    u = kernels.law_command(K, x, x_ref, u_ff, e, (1.0, 0.5, 0.2, 0.6),
                            tuple(K[2, [0, 3, 7]]), tuple(K[1, [1, 4, 6]]))
    M = rng.normal(size=(4, 4))
    coeffs = (400.0, 3000.0, 20000.0, 1e4, 6e5, 1e-9)
    mixes = [kernels.mix(tuple(w), True, coeffs, M)
             for w in ((4.6, 0.01, -0.01, 0.001), tuple(rng.normal(size=4) * 100.0))]
    flat = kernels.thrust_attitude_rates(*(tuple(rng.normal(size=3)) for _ in range(4)),
                                         rng.normal(), rng.normal(), (1.2, 9.81, 0.1))
    return u, e, mixes, flat


def _same_to_the_bit(built, jit, kernel_set, seed):
    if kernel_set is native.EKF:
        p_aot, dx_aot, said_aot = _run_ekf(built, seed)
        p_jit, dx_jit, said_jit = _run_ekf(jit, seed)
        assert said_aot == said_jit and said_aot[0]
        np.testing.assert_array_equal(p_aot, p_jit)
        np.testing.assert_array_equal(dx_aot, dx_jit)
    else:
        u_aot, e_aot, mixes_aot, flat_aot = _run_control(built, seed)
        u_jit, e_jit, mixes_jit, flat_jit = _run_control(jit, seed)
        assert u_aot == u_jit and mixes_aot == mixes_jit and flat_aot == flat_jit
        assert mixes_aot[1][1], "the second mix is meant to saturate"
        np.testing.assert_array_equal(e_aot, e_jit)


@needs_compiler
@pytest.mark.parametrize("kernel_set", native.SETS, ids=lambda k: k.built_name)
def test_the_built_kernels_compute_what_the_jit_computes(tmp_path, monkeypatch, kernel_set):
    # GIVEN the kernels built ahead of time into a fresh folder
    path = build_kernels.build(kernel_set, tmp_path)
    assert path.exists()
    monkeypatch.syspath_prepend(str(tmp_path))
    built = importlib.import_module(kernel_set.built_name)
    jit = importlib.import_module(kernel_set.source)
    try:
        # THEN it records the source it was built from, and numba's JIT of the same
        # functions gives the same numbers to the last bit
        assert built.source_digest() == kernel_set.source_digest()
        for seed in range(3):
            _same_to_the_bit(built, jit, kernel_set, seed)
    finally:
        sys.modules.pop(kernel_set.built_name, None)


def test_a_module_built_from_other_source_is_not_flown(tmp_path, monkeypatch):
    # GIVEN a module of that name built from another ekf_kernels.py (its digest differs)
    (tmp_path / "stale_kernels.py").write_text(
        "def source_digest():\n    return -1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    # WHEN it is loaded THEN the JIT of this source flies, and says why
    kernels, build = native.load(native.EKF, "stale_kernels")
    assert kernels is ekf_kernels
    assert "built from another ekf_kernels.py" in build
    # AND a module that is not there at all is the JIT as well
    kernels, build = native.load(native.CONTROL, "autopilot.control._no_such_kernels")
    assert kernels is control_kernels and "_control_kernels_aot not built" in build


@needs_compiler
def test_the_installed_builds_are_the_ones_flown():
    # make builds the modules beside their sources after installing: this interpreter
    # runs them
    assert ekf_native.BUILD == control_native.BUILD == native.AHEAD_OF_TIME
    assert ekf_native.fuse_group is not ekf_kernels.fuse_group
    assert control_native.law_command is not control_kernels.law_command


#: python -m autopilot with the built module hidden (an import of it fails, as when it
#: was never built), or not
_START = """
import runpy, sys
if sys.argv.pop(1) == "hide":
    sys.modules[{name!r}] = None
runpy.run_module("autopilot", run_name="__main__", alter_sys=True)
"""


def _start_line(tmp_path, hide: bool) -> str:
    """What the autopilot writes to stderr up to its start line (links open), then stopped."""
    args = [sys.executable, "-c", _START.format(name=native.EKF.built_module),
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
           f"{native.EKF.built_name} not built" in said
    assert said.rstrip().splitlines()[-1].startswith("autopilot: system")
    # AND with them there it says nothing of it
    said = _start_line(tmp_path / "kept", hide=False)
    assert "kernels" not in said and "autopilot: system" in said
