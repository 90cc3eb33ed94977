# test_footprint.py - what the autopilot's start path imports, and the paths left out of it
"""The start path of ``python -m autopilot`` (its ``__main__``, ``autopilot.app`` and the
FlightCore they build: the imports and the LQR design before the first HEARTBEAT) leaves
out what only a rare path needs, so that the start stays as light as the flight code
allows (bench/bench_footprint.py measures it):

- the PID cascade (``--controller pid``), ``autopilot.control.pid_cascade``, and what
  only its design needs: python-control (which imports matplotlib) and scipy.signal
  (the LQR's Riccati equations and its zero-order hold come from scipy.linalg);
- numba and LLVM: the EKF's and the control frame's kernels are extension modules built
  ahead of time (``autopilot.build_kernels``; where they could not be built they run on
  the JIT, and ``tests/test_native_kernels.py`` says whether they should have been);
- the delay design's worker pool (``multiprocessing``, ``concurrent.futures.process``),
  started at the first late frame of a real-time loop.

Each check runs in a fresh interpreter: this one has imported everything already.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from autopilot import native
from autopilot.control import control_native
from autopilot.estimation import ekf_native
from tests.stack import PROJECT

#: Modules the start path must not import (each is imported when its path is taken)
PID_DESIGN = ("autopilot.control.pid_cascade", "control", "matplotlib", "scipy.signal")
JIT_RUNTIME = ("numba", "llvmlite") \
    if ekf_native.BUILD == control_native.BUILD == native.AHEAD_OF_TIME else ()
LEFT_OUT = (*PID_DESIGN, *JIT_RUNTIME, "multiprocessing", "concurrent.futures.process")

_BUILD_CORE = """
import json, sys
import autopilot.__main__, autopilot.app
from autopilot import parameters
from autopilot.config import CONFIG_DIR
from autopilot.control.config import load_controller
from autopilot.core import FlightCore
from autopilot.estimation.select import load_estimator_config
from autopilot.vehicle.params import load_vehicle
core = FlightCore(load_vehicle(), load_controller(None, sys.argv[1]), load_estimator_config(),
                  parameters.defaults(CONFIG_DIR))
print(json.dumps({"loaded": [m for m in json.loads(sys.argv[2]) if m in sys.modules],
                  "pid": core.pid is not None}))
"""

_FIRST_LATE_FRAME = """
import json, sys, time
from autopilot.control.config import load_controller
from autopilot.control.delay_adaptation import DelayAdaptation
from autopilot.vehicle.params import load_vehicle
adaptation = DelayAdaptation(load_vehicle(), load_controller())
before = "multiprocessing" in sys.modules
adaptation.add([0.012])            # one loop delay measured: 3 frames at 250 Hz
deadline = time.monotonic() + 120.0
while (design := adaptation.poll()) is False and time.monotonic() < deadline:
    time.sleep(0.05)
adaptation.close()
print(json.dumps({"before": before, "after": "multiprocessing" in sys.modules,
                  "range": adaptation.range_frames,
                  "designed_for": None if design is False else design.delay_frames}))
"""


def _child(code: str, *args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", code, *args], cwd=PROJECT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize("controller", ["lqr", "lqi"])
def test_the_start_path_leaves_out_what_only_rare_paths_need(controller):
    # GIVEN the modules python -m autopilot imports before its first HEARTBEAT
    # WHEN a fresh interpreter imports them and builds the flight core (the LQR design)
    seen = _child(_BUILD_CORE, controller, json.dumps(LEFT_OUT))
    # THEN neither the PID cascade, its design's libraries, numba nor the worker pool's
    # modules came with them
    assert seen == {"loaded": [], "pid": False}


def test_the_pid_cascade_is_imported_when_it_flies():
    # GIVEN --controller pid WHEN the flight core is built
    seen = _child(_BUILD_CORE, "pid", json.dumps(LEFT_OUT))
    # THEN the cascade flies, and only its module and its design's libraries came: no
    # worker pool before a delay
    assert seen == {"loaded": list(PID_DESIGN), "pid": True}


def test_the_pid_cascade_takes_a_delay_design_and_a_vehicle_change():
    # GIVEN a flight core flying the PID cascade (its module imported where it is used)
    from autopilot import parameters
    from autopilot.config import CONFIG_DIR
    from autopilot.control.config import load_controller
    from autopilot.control.pid_cascade import derive_gains, gains_for_delay
    from autopilot.core import FlightCore
    from autopilot.estimation.select import load_estimator_config
    from autopilot.vehicle.params import load_vehicle
    values = parameters.defaults(CONFIG_DIR)
    config = load_controller(None, "pid")
    core = FlightCore(load_vehicle(), config, load_estimator_config(), values)
    undelayed = derive_gains(core.vehicle, config.rate_hz)
    assert core.pid.gains == undelayed
    # WHEN the delay adaptation hands it the gains for a loop 3 frames late
    late = gains_for_delay(core.vehicle, config, 3, 3)
    assert late != undelayed
    core._fly_design(late)
    # THEN it flies them
    assert core.pid.gains == late
    # AND WHEN the idle speed changes (disarmed), THEN the cascade is rebuilt for it
    idle = values["MOT_SPD_MIN"] + 10.0
    assert core.apply_parameter("MOT_SPD_MIN", {**values, "MOT_SPD_MIN": idle}) is None
    assert core.pid.vehicle.rotor_speed_min_rad_s == idle


def test_the_worker_pool_comes_with_the_first_late_frame():
    # GIVEN the delay adaptation of a real-time loop, no delay measured yet
    # WHEN a delay of 3 frames is measured and the adaptation polled until it answers
    seen = _child(_FIRST_LATE_FRAME)
    # THEN the pool's modules were not there before, and the worker designed the law
    # for the delay (the design's middle of the 3..3 frames measured)
    assert seen == {"before": False, "after": True, "range": [3, 3], "designed_for": 3}
