# test_instance_lock.py - one vehicle, one process (issue 14): instance locks, exclusive UDP inputs
"""A second autopilot of a vehicle refuses to start, naming the instance, the PID that
holds it and ``--instance N``; the lock dies with its holder (SIGKILL included); no UDP
input the autopilot binds can be shared with another process.

Every process here keeps its state in the test's folder (``--params`` in `tmp_path`, or
``XDG_STATE_HOME`` pointed there) and talks on free ports, so the user's own instances
and a parallel test run are never touched."""
import errno
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from autopilot.instance_lock import InstanceLocked, acquire, instance_state_dir
from autopilot.links.mavlink import PortInUse, encoder, mavlink as M, mavutil, open_connection
from gcs_scripts.spawn import Children
from stack import PROJECT, GcsClient, Stack, free_udp_port, wait_until

HOLD = 4 << 16 | 3 << 24   # PX4 custom_mode: AUTO (4) / LOITER (3), a finished takeoff
START_S = 60.0     # wall: an autopilot's start (imports ~3 s) on a loaded 2-core machine


def _holder(code: str, env: dict | None = None) -> subprocess.Popen:
    """A Python child that runs `code`, then prints 'ready' and sleeps until killed."""
    child = subprocess.Popen([sys.executable, "-c", f"{code}\nprint('ready', flush=True)\n"
                              "import time; time.sleep(600)"],
                             stdout=subprocess.PIPE, text=True, cwd=PROJECT, env=env)
    assert child.stdout.readline().strip() == "ready"
    return child


def _kill(child: subprocess.Popen) -> None:
    child.kill()
    child.wait(10)


def _autopilot(*args: str) -> list[str]:
    return [sys.executable, "-m", "autopilot", *args]


def _exit_code(process: subprocess.Popen, timeout_s: float, poll=None) -> int:
    wait_until(lambda: process.poll() is not None, timeout_s, "the second autopilot to exit",
               poll=poll)
    return process.returncode


# ------------------------------------------------------------------ the module in-process
def test_a_lock_held_by_another_process_is_refused_naming_it_until_that_process_dies(tmp_path):
    # GIVEN a child process holding the autopilot lock of instance 7
    path = tmp_path / "params.txt.lock"
    child = _holder(f"from autopilot.instance_lock import acquire\n"
                    f"lock = acquire('autopilot', 7, {str(path)!r})")
    try:
        # WHEN this process asks for the same lock
        with pytest.raises(InstanceLocked) as refused:
            acquire("autopilot", 7, path)
        # THEN it is refused, naming the instance, the holder's PID and --instance N
        e = refused.value
        assert (e.instance, e.pid, e.path) == (7, child.pid, path)
        text = str(e)
        assert "instance 7" in text and f"PID {child.pid}" in text and "--instance N" in text
    finally:
        # WHEN the holder dies by SIGKILL (no exit handler runs)
        _kill(child)
    # THEN the kernel has dropped its lock: this process takes it and names itself
    with acquire("autopilot", 7, path) as lock:
        assert lock.held
        assert path.read_text() == f"{os.getpid()}\n"


def test_the_lock_is_per_instance_and_per_kind_in_the_instance_state_folder(tmp_path, monkeypatch):
    # GIVEN the state folder in tmp_path, and instance 3's simulator lock held
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    sim3 = acquire("sitl", 3)
    # THEN it is the file the issue names: under the instance's state folder, by kind
    assert sim3.path == tmp_path / "quadpilot" / "instance_3" / "sitl.lock"
    assert instance_state_dir(3) == sim3.path.parent
    # AND a second simulator of instance 3 is refused, one of instance 4 is not, nor is
    # instance 3's autopilot (its lock is another file)
    with pytest.raises(InstanceLocked):
        acquire("sitl", 3)
    with acquire("sitl", 4), acquire("autopilot", 3):
        pass
    # WHEN the holder releases it, THEN the next one takes it
    sim3.release()
    acquire("sitl", 3).release()


# ------------------------------------------------------------- UDP inputs are exclusive
@pytest.mark.parametrize("form", ["udpin", "udp"])
def test_no_process_can_share_a_udp_input_the_autopilot_listens_on(form):
    # GIVEN the autopilot's link listening on a port (pymavlink would set SO_REUSEADDR)
    port = free_udp_port()
    link = open_connection(f"{form}:127.0.0.1:{port}", system_id=1)
    try:
        # WHEN pymavlink's own udpin (SO_REUSEADDR, as MAVProxy's or an autopilot's on main)
        # binds the same port
        # THEN the kernel refuses it: a socket without SO_REUSEADDR cannot be shared
        with pytest.raises(OSError) as taken:
            mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        assert taken.value.errno == errno.EADDRINUSE
    finally:
        link.close()


def test_a_udp_input_held_by_another_process_is_refused_naming_that_process():
    # GIVEN another process listening on a port with pymavlink's udpin (SO_REUSEADDR)
    port = free_udp_port()
    child = _holder(f"from pymavlink import mavutil\n"
                    f"c = mavutil.mavlink_connection('udpin:127.0.0.1:{port}')")
    try:
        # WHEN the autopilot's link of instance 0 asks for the same port
        with pytest.raises(PortInUse) as refused:
            open_connection(f"udpin:127.0.0.1:{port}", system_id=1, instance=0)
        # THEN it is refused, naming the port, the holder and how to run another vehicle
        e = refused.value
        assert e.errno == errno.EADDRINUSE and e.holders == [child.pid]
        assert f"udp 127.0.0.1:{port}" in e.strerror and f"PID {child.pid}" in e.strerror
        assert "--instance N" in e.strerror
    finally:
        _kill(child)


def test_an_exclusive_udp_input_still_serves_its_clients():
    # GIVEN the autopilot's link listening, and a client (a pymavlink udpout)
    port = free_udp_port()
    link = open_connection(f"udpin:127.0.0.1:{port}", system_id=1)
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255)
    try:
        # WHEN the client sends a HEARTBEAT
        client.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # THEN the link receives it, and its answer goes back to that client
        got = []
        wait_until(lambda: got, 5.0, "the heartbeat at the link",
                   poll=lambda: got.extend(m for m in [link.recv_msg()] if m is not None))
        assert got[0].get_type() == "HEARTBEAT" and got[0].get_srcSystem() == 255
        link.write(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0, 3).pack(encoder(1)))
        answer = client.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert answer is not None and answer.get_srcSystem() == 1
    finally:
        client.close()
        link.close()


# ------------------------------------------------------------------- through the processes
def test_a_second_autopilot_of_a_flying_vehicle_refuses_and_the_first_flies_on(tmp_path):
    with Stack(tmp_path, truth=False, instance=0) as stack:
        gcs = stack.gcs
        # GIVEN instance 0 hovering 2.5 m up after a takeoff, in Hold (the takeoff done)
        stack.take_off_and_hover()
        gcs.wait("HEARTBEAT", 30, lambda m: m.type == M.MAV_TYPE_QUADROTOR
                 and m.custom_mode == HOLD)
        first = gcs.vehicle_address
        first_pid = stack.children.pids["autopilot"]
        since = time.monotonic()
        # WHEN the same command line is started again (a user's forgotten terminal)
        with Children(stop_timeout_s=5.0) as children:
            second = children.start("second", _autopilot(
                "--instance", "0", "--sim", f"udp:127.0.0.1:{stack.sim_port}",
                "--gcs", f"udpout:127.0.0.1:{gcs.port}", "--params", str(stack.params_path)),
                tmp_path / "second.log")
            code = _exit_code(second, START_S, poll=lambda: gcs.recv(0.05))
        refused = (tmp_path / "second.log").read_text()
        exit_sim_ms = gcs.sim_ms
        # ... and the first pair is watched on for 2 s simulated and 3 heartbeats in all
        wait_until(lambda: gcs.messages("LOCAL_POSITION_NED", since)[-1:]
                   and gcs.messages("LOCAL_POSITION_NED")[-1].time_boot_ms >= exit_sim_ms + 2000
                   and len(gcs.messages("HEARTBEAT", since)) >= 3, 30,
                   "2 s simulated and 3 heartbeats", poll=lambda: gcs.recv(0.05))
        # THEN the second exits 1 at once, naming the instance, the first's PID, --instance N
        assert code == 1, refused
        assert "instance 0" in refused and f"PID {first_pid}" in refused, refused
        assert "--instance N" in refused, refused
        # AND nothing of it reached the simulator (on main its heartbeats moved the
        # simulator's peer to it) or the ground station (one vehicle address, as before)
        assert "autopilot now at" not in stack.log("sitl"), stack.log("sitl")
        assert sorted(gcs.conn.clients) == [first]
        # AND the first keeps its heartbeats (armed, its mode) and its hover
        beats = [m for m in gcs.messages("HEARTBEAT", since) if m.type == M.MAV_TYPE_QUADROTOR]
        assert len(beats) >= 3
        assert all(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and m.custom_mode == HOLD
                   for m in beats)
        track = gcs.messages("LOCAL_POSITION_NED", since)
        # Measured: max |z + 2.5| 0.56 mm, horizontal 5e-10 m, over 17-22 s simulated
        # (perfect sensors; pytest -s with a print, 2 runs): 1 cm is 18x the height figure.
        assert max(abs(m.z + 2.5) for m in track) < 0.01
        assert max(math.hypot(m.x, m.y) for m in track) < 0.01
    assert stack.exit_codes == {"autopilot": 0, "sitl": 0}, stack.log("autopilot")


def test_after_the_holder_is_sigkilled_a_new_autopilot_takes_the_instance(tmp_path):
    # GIVEN instance 0 run with its default parameter file (its state folder in tmp_path)
    # and a free simulator port (nobody answers: the autopilot waits for frames)
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    lock = tmp_path / "state" / "quadpilot" / "instance_0" / "params.txt.lock"
    gcs = GcsClient()
    argv = _autopilot("--instance", "0", "--sim", f"udp:127.0.0.1:{free_udp_port()}",
                      "--gcs", f"udpout:127.0.0.1:{gcs.port}")
    try:
        with Children(stop_timeout_s=5.0) as children:
            first = children.start("first", argv, tmp_path / "first.log", env=env)
            gcs.wait_heartbeat(START_S)
            # ... holding its instance: the same command line again is refused
            second = children.start("second", argv, tmp_path / "second.log", env=env)
            assert _exit_code(second, START_S, poll=lambda: gcs.recv(0.05)) == 1
            refused = (tmp_path / "second.log").read_text()
            assert "instance 0" in refused and f"PID {first.pid}" in refused, refused
            assert "--instance N" in refused and str(lock) in refused, refused
            assert len(gcs.conn.clients) == 1      # the refused one sent nothing
            # WHEN the first is killed with SIGKILL (no handler, no clean-up of any kind)
            os.kill(first.pid, signal.SIGKILL)
            first.wait(10)
            # THEN the same command line starts: the lock died with its holder, and the
            # new autopilot is heard from its own address
            third = children.start("third", argv, tmp_path / "third.log", env=env)
            wait_until(lambda: len(gcs.conn.clients) == 2, START_S,
                       "the new autopilot's first message", poll=lambda: gcs.recv(0.05))
            assert third.poll() is None, (tmp_path / "third.log").read_text()
            assert lock.read_text() == f"{third.pid}\n"
    finally:
        gcs.close()


def test_a_second_autopilot_is_refused_a_udp_input_another_holds(tmp_path):
    # GIVEN an autopilot of instance 1 whose ground-station link listens on a port
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    port, gcs = free_udp_port(), GcsClient()
    listen = ["--sim", f"udp:127.0.0.1:{free_udp_port()}", "--gcs", f"udpin:127.0.0.1:{port}",
              "--gcs", f"udpout:127.0.0.1:{gcs.port}"]
    try:
        with Children(stop_timeout_s=5.0) as children:
            first = children.start("first", _autopilot("--instance", "1", *listen),
                                   tmp_path / "first.log", env=env)
            gcs.wait_heartbeat(START_S)
            # WHEN an autopilot of another instance (another lock) is told the same port
            second = children.start("second", _autopilot("--instance", "2", *listen),
                                    tmp_path / "second.log", env=env)
            # THEN it exits 1 naming the port, the holder's PID and --instance N
            assert _exit_code(second, START_S) == 1
            refused = (tmp_path / "second.log").read_text()
            assert f"cannot bind udp 127.0.0.1:{port}" in refused, refused
            assert f"PID {first.pid}" in refused and "--instance N" in refused, refused
            # AND the first runs on
            gcs.wait("HEARTBEAT", 5, lambda m: m.type == M.MAV_TYPE_QUADROTOR)
            assert first.poll() is None
    finally:
        gcs.close()


def test_on_its_instance_simulator_link_an_autopilot_needs_the_instance_lock_too(tmp_path):
    # GIVEN instance 99's autopilot lock held by another process (as by a user's
    # `python -m autopilot --instance 99` with its default links), the state in tmp_path
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    child = _holder("from autopilot.instance_lock import acquire\n"
                    "lock = acquire('autopilot', 99)", env)
    gcs = GcsClient()
    own_params = ["--params", str(tmp_path / "params.txt"),
                  "--gcs", f"udpout:127.0.0.1:{gcs.port}"]
    try:
        with Children(stop_timeout_s=5.0) as children:
            # WHEN an autopilot of instance 99 on its own simulator link (no --sim: port
            # 4659) starts with a parameter file of its own, as fly_circle --spawn does
            spawned = children.start("spawned", _autopilot("--instance", "99", *own_params),
                                     tmp_path / "spawned.log", env=env)
            # THEN it refuses before binding or sending anything, naming the holder
            assert _exit_code(spawned, START_S) == 1
            refused = (tmp_path / "spawned.log").read_text()
            lock = tmp_path / "state" / "quadpilot" / "instance_99" / "autopilot.lock"
            assert "instance 99" in refused and f"PID {child.pid}" in refused, refused
            assert "--instance N" in refused and str(lock) in refused, refused
            # AND WHEN it is given a simulator link of its own (--sim: a test, a relay)
            # THEN the instance's lock is not its to take: it starts
            relayed = children.start("relayed", _autopilot(
                "--instance", "99", *own_params, "--sim", f"udp:127.0.0.1:{free_udp_port()}"),
                tmp_path / "relayed.log", env=env)
            gcs.wait_heartbeat(START_S)
            assert relayed.poll() is None, (tmp_path / "relayed.log").read_text()
    finally:
        gcs.close()
        _kill(child)


def test_a_second_simulator_of_an_instance_exits_at_once_naming_the_first(tmp_path):
    # GIVEN instance 93's simulator lock held (by this process, as a running simulator
    # holds it; XDG_STATE_HOME in tmp_path: the user's own vehicles are not touched)
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path)}
    path = tmp_path / "quadpilot" / "instance_93" / "sitl.lock"
    with acquire("sitl", 93, path):
        # WHEN `python -m sitl --instance 93` starts (no --port: a user's simulator)
        run = subprocess.run([sys.executable, "-m", "sitl", "--instance", "93"], env=env,
                             cwd=PROJECT, capture_output=True, text=True, timeout=60)
    # THEN it exits 1 before binding its port, naming the instance, the PID and the way out
    assert run.returncode == 1, run.stderr
    assert f"instance 93 already has a running sitl: PID {os.getpid()}" in run.stderr
    assert "--instance N" in run.stderr and "cannot bind" not in run.stderr
