# The README's two commands: `make run` and `make test`. Both create .venv and install
# the project into it on a fresh machine; the stamps make that a no-op afterwards.
# Two install sets: `make run` only what flying needs, `make test` adds the test and
# study extras and MAVProxy.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip install --quiet --disable-pip-version-check
RUN_STAMP := $(VENV)/.installed-run
TEST_STAMP := $(VENV)/.installed-test
KERNELS_STAMP := $(VENV)/.built-kernels
# MAVProxy with --no-deps: its declared dependencies add vtk and opencv-python (~850 MB)
# for GUI modules the tests never load (tests/test_client_mavproxy.py passes without them).
MAVPROXY := MAVProxy==1.8.75
OUT ?= runs/latest
PAPER_OUT ?= runs/paper

.PHONY: run test bench reproduce clean

$(RUN_STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) -e .
	# The plant's kernels compiled once into numba's cache, so no process pays at its start.
	$(PY) -c "import sitl.dynamics"
	touch $(RUN_STAMP)

# The EKF's and the control frame's kernels compiled ahead of time into extension modules
# (the autopilot then loads neither numba nor LLVM: ~115 MB); again whenever their source
# changes. Without a C compiler it says so, and the autopilot runs them on numba's JIT.
KERNEL_SOURCES := autopilot/estimation/ekf_kernels.py autopilot/control/control_kernels.py
$(KERNELS_STAMP): $(RUN_STAMP) $(KERNEL_SOURCES) autopilot/build_kernels.py autopilot/native.py
	$(PY) -m autopilot.build_kernels
	touch $(KERNELS_STAMP)

$(TEST_STAMP): $(KERNELS_STAMP) pyproject.toml Makefile
	$(PIP) -e '.[test,study]'
	$(PIP) --no-deps $(MAVPROXY)
	touch $(TEST_STAMP)

run: $(KERNELS_STAMP)
	$(PY) -m gcs_scripts.fly_circle --spawn --out $(OUT)

test: $(TEST_STAMP)
	$(PY) -m pytest -q

bench: $(KERNELS_STAMP)
	$(PY) -m bench.bench_core --out runs/bench_core.json
	$(PY) -m bench.bench_codec --out runs/bench_codec.json
	$(PY) -m bench.bench_stack --out runs/bench_stack.json --core runs/bench_core.json
	$(PY) -m bench.bench_footprint --out runs/bench_footprint.json

reproduce: $(KERNELS_STAMP)
	$(PY) -m experiments.reproduce_paper --out $(PAPER_OUT)

clean:
	rm -rf $(VENV) runs .pytest_cache autopilot/*/_*_kernels_aot*.so
