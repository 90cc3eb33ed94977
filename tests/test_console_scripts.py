# test_console_scripts.py - the installed commands are the `python -m` programs
"""pyproject.toml's [project.scripts] (quadpilot-sitl, quadpilot-autopilot,
quadpilot-fly-circle) as pip installs them into the environment's bin/: each runs the
same main as its ``python -m`` form, and its exit status comes through the wrapper."""
from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
SCRIPTS = tomllib.loads((PROJECT / "pyproject.toml").read_text())["project"]["scripts"]

# (command, arguments the program refuses, the error it prints, its `python -m` form)
REFUSALS = [
    ("quadpilot-sitl", ["--speed", "0"], "must be a positive finite number", "sitl"),
    ("quadpilot-autopilot", ["--instance", "200"], "--instance must be 0..99", "autopilot"),
    ("quadpilot-fly-circle", ["--laps", "0"], "--laps must be at least 1",
     "gcs_scripts.fly_circle"),
]


def test_each_console_script_names_the_main_of_its_python_m_form():
    # GIVEN pyproject.toml's scripts
    # THEN there are the three the README documents, each the main of its module
    assert SCRIPTS == {"quadpilot-sitl": "sitl.__main__:main",
                       "quadpilot-autopilot": "autopilot.__main__:main",
                       "quadpilot-fly-circle": "gcs_scripts.fly_circle:main"}


@pytest.mark.parametrize("command,args,error,module", REFUSALS)
def test_a_console_script_refuses_as_its_python_m_form_does(command, args, error, module):
    # GIVEN the command installed beside this interpreter (make test installs the project)
    script = BIN / command
    assert script.is_file(), f"{script} is not installed: run `make test` (pip install -e .)"
    # WHEN it and its `python -m` form are given the same bad argument
    by_script = subprocess.run([str(script), *args], capture_output=True, text=True,
                               timeout=60)
    by_module = subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                               text=True, timeout=60)
    # THEN both exit 2 (argparse's status, passed through the wrapper's sys.exit) with the
    # same error, each under the name it was run by (its usage line, its error's prefix)
    assert by_script.returncode == by_module.returncode == 2
    assert error in by_script.stderr
    assert by_script.stderr.startswith(f"usage: {command} ")
    assert by_module.stderr.startswith(f"usage: python -m {module} ")
    # (the usage wraps at another column with another name: the error lines are compared)
    last = by_script.stderr.splitlines()[-1]
    assert last.replace(command, f"python -m {module}") == by_module.stderr.splitlines()[-1]
