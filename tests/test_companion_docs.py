# test_companion_docs.py - what docs/companion.md tells a user to run is what the code takes
"""The deployment page's systemd unit: systemd accepts it, and its ExecStart is a command
line the autopilot's parser takes (a renamed or removed flag fails here, not on the
vehicle). The page's other set-ups are exercised by the tests it names."""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parent.parent
PAGE = PROJECT / "docs" / "companion.md"
INSTALLED = "/opt/quadpilot/.venv/bin/quadpilot-autopilot"   # the page's install prefix


def unit_text() -> str:
    (block,) = re.findall(r"```ini\n(.*?)```", PAGE.read_text(), re.S)
    return block


def exec_start() -> list[str]:
    (line,) = [ln for ln in unit_text().splitlines() if ln.startswith("ExecStart=")]
    return shlex.split(line.removeprefix("ExecStart="))


def test_the_page_names_only_tests_that_exist():
    # GIVEN the tests the page says exercise it
    named = set(re.findall(r"tests/(test_\w+\.py)", PAGE.read_text()))
    # THEN each is in the suite
    assert named and all((PROJECT / "tests" / name).is_file() for name in named), named


def test_the_units_command_line_is_one_the_autopilot_takes():
    # GIVEN the unit's ExecStart, the installed console script of the page's prefix
    argv = exec_start()
    assert argv[0] == INSTALLED
    # WHEN its arguments are given to this environment's autopilot, with an instance out
    # of range appended (argparse reads every argument first, then the range is checked:
    # the autopilot exits 2 before it binds, opens or writes anything)
    run = subprocess.run([sys.executable, "-m", "autopilot", *argv[1:], "--instance", "200"],
                         capture_output=True, text=True, timeout=60)
    # THEN the only complaint is the appended one: every flag of the unit is known and
    # its value well-formed
    assert run.returncode == 2
    assert run.stderr.strip().endswith("error: --instance must be 0..99"), run.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_accepts_the_unit(tmp_path):
    # GIVEN the unit, its ExecStart pointed at this environment's console script
    script = Path(sys.executable).with_name("quadpilot-autopilot")
    assert script.is_file(), "the console script is not installed: make test"
    unit = tmp_path / "quadpilot-autopilot.service"
    unit.write_text(unit_text().replace(INSTALLED, str(script)))
    # WHEN systemd checks it
    run = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                         text=True, timeout=60)
    # THEN it has nothing to say (an unknown key or a bad value is printed, exit 0 or not)
    assert run.returncode == 0 and run.stdout + run.stderr == "", run.stdout + run.stderr
