# test_two_hosts.py - the simulator and the autopilot on two addresses; binding only where told
"""Two hosts (issue 13): neither process assumes 127.0.0.1 for the other.

The simulator binds 127.0.0.2 (``--bind``), the autopilot 127.0.0.1 (its default for a
simulator on loopback) and sends to 127.0.0.2: two addresses, as two machines would
have, on this one's loopback (the tests talk to nothing else). The flight is the
lossy-link test's short mission (take off to 3 m, 10 m north, land) in lockstep with
the clock held while disarmed, so it is deterministic: it must give the truth file of
the same flight on one address, byte for byte. And an address beyond loopback is
refused by both processes before they bind anything, unless ``--allow-remote``.
"""
from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from stack import PROJECT, Stack, read_truth
from test_lossy_link import fly, tilt_deg

SIM_HOST = "127.0.0.2"
#: RFC 5737 TEST-NET-1: documentation only, an address no machine has
ABSENT = "192.0.2.1"


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _held_flight(folder, sim_host: str | None) -> tuple[bytes, str]:
    """The mission flown in lockstep, held while disarmed from 8 s; the simulator on
    `sim_host` (None: Stack's 127.0.0.1). (truth bytes, simulator log)."""
    sim_args, autopilot_args = ["--hold-disarmed-after", "8"], []
    if sim_host is not None:
        port = _free_port(sim_host)   # (after Stack's own --port and --sim: they win)
        sim_args += ["--bind", sim_host, "--port", str(port)]
        autopilot_args = ["--sim", f"udp:{sim_host}:{port}"]
    with Stack(folder, sim_args=sim_args, autopilot_args=autopilot_args) as stack:
        fly(stack, 120.0, held=True)
        return stack.truth_path.read_bytes(), stack.log("sitl")


def test_a_simulator_on_another_address_flies_the_one_address_flight(tmp_path):
    # GIVEN the simulator on 127.0.0.2 and the autopilot on 127.0.0.1
    truth, log = _held_flight(tmp_path / "two", SIM_HOST)
    # THEN the simulator bound 127.0.0.2 and heard the autopilot from 127.0.0.1
    assert f"udp {SIM_HOST}:" in log and "autopilot connected from 127.0.0.1:" in log, log
    # AND it flew the mission: up to 3 m, 10 m north, landed there, level all along
    header, rows = read_truth(tmp_path / "two" / "truth.csv")
    table = [dict(zip(header, r)) for r in rows]
    top = max(r["up_m"] for r in table)
    last = table[-1]
    assert 2.9 < top < 3.2, top
    assert abs(last["north_m"] - 10.0) < 0.1 and abs(last["east_m"]) < 0.1, last
    assert last["up_m"] == 0.0
    assert max(tilt_deg(r) for r in table) < 15.0
    # AND it is the flight of one address, byte for byte (lockstep, held: nothing in it
    # depends on where the datagrams went)
    one, _ = _held_flight(tmp_path / "one", None)
    assert truth == one
    print(f"two addresses: {len(rows)} truth rows, top {top:.3f} m, landed "
          f"{last['north_m']:.3f} m north; identical to one address")


def _run(argv: list[str], timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], cwd=PROJECT, capture_output=True,
                          text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def absent_address() -> str:
    """ABSENT, checked to be no address of this machine (a bind there fails)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((ABSENT, 0))
        except OSError:
            return ABSENT
    pytest.skip(f"this machine has {ABSENT}")


def test_the_simulator_binds_beyond_loopback_only_with_allow_remote(absent_address):
    port = str(_free_port("127.0.0.1"))
    for host in (absent_address, "0.0.0.0"):
        # WHEN told to bind a non-loopback address without --allow-remote
        done = _run(["-m", "sitl", "--bind", host, "--port", port])
        # THEN it exits 2 saying why, before binding (a bind of ABSENT would fail: 1)
        assert done.returncode == 2, done.stderr
        assert f"--bind {host} is not a loopback address" in done.stderr
        assert "--allow-remote" in done.stderr
    # WHEN --allow-remote is given THEN it warns that the link is unsigned and only then
    # binds (which fails for an address this machine does not have: exit 1)
    done = _run(["-m", "sitl", "--bind", absent_address, "--allow-remote", "--port", port])
    assert done.returncode == 1, done.stderr
    warning, failure = done.stderr.splitlines()[:2]
    assert "never signed" in warning and "cannot bind" in failure, done.stderr


@pytest.mark.parametrize("args, says", [
    (["--sim", f"udp:{SIM_HOST}:5000", "--sim-bind", ABSENT], "is not a loopback address"),
    (["--sim", f"udp:{SIM_HOST}:5000", "--sim-bind", "0.0.0.0"], "is not a loopback address"),
    (["--sim", f"udp:{ABSENT}:5000"], "is not on this machine: give --sim-bind"),
    (["--sim", f"udp:{SIM_HOST}:5000", "--gcs", f"udpout:{ABSENT}:14550"],
     "reaches beyond this machine"),
], ids=["sim-bind", "sim-bind-any", "remote-simulator", "remote-gcs"])
def test_the_autopilot_binds_beyond_loopback_only_with_allow_remote(tmp_path, absent_address,
                                                                    args, says):
    # WHEN a link beyond loopback is asked for without --allow-remote
    done = _run(["-m", "autopilot", "--params", str(tmp_path / "params.txt"), *args])
    # THEN it exits 2 with one line saying why and how, before binding anything
    assert done.returncode == 2, done.stderr
    assert says in done.stderr and "--allow-remote" in done.stderr, done.stderr
    assert "cannot bind" not in done.stderr


def test_allow_remote_warns_that_the_links_are_unsigned_before_binding(tmp_path,
                                                                       absent_address):
    # WHEN the autopilot may bind beyond loopback, at an address this machine lacks
    done = _run(["-m", "autopilot", "--params", str(tmp_path / "params.txt"), "--sim",
                 f"udp:{SIM_HOST}:5000", "--sim-bind", absent_address, "--allow-remote"])
    # THEN it says what is unsigned first, and then fails at the bind itself (exit 1)
    assert done.returncode == 1, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("autopilot:")]
    assert "simulator link is never signed" in lines[0], lines
    assert "ground-station links are unsigned" in lines[0], lines
    assert f"cannot bind udp {absent_address}" in lines[1], lines
