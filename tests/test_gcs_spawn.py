"""gcs_scripts as processes: children always stopped, command lines, and the protocol
side of upload_mission and fly_circle against a fake autopilot on a fast clock."""
import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pymap3d
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs_scripts import fly_circle, upload_mission  # noqa: E402
from gcs_scripts.spawn import ChildExited, Children  # noqa: E402

mavlink = mavutil.mavlink
PROJECT = Path(__file__).resolve().parent.parent
SLEEPER = [sys.executable, "-c", "import time; time.sleep(60)"]


def _alive(pid: int) -> bool:
    """True if `pid` runs (a zombie nobody has reaped yet counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _all_gone(pids, timeout_s=10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.05)
    return False


def _sleeper_writing_pid(path: Path) -> list[str]:
    """A child command that writes its pid to `path` and sleeps."""
    return [sys.executable, "-c",
            f"import os, time; open({str(path)!r}, 'w').write(str(os.getpid())); time.sleep(60)"]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def keep_signal_handlers():
    # fly_circle.main installs SIGTERM/SIGHUP handlers; give pytest its own back.
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


# ------------------------------------------------------------------ Children in-process
def test_children_are_stopped_when_the_block_raises(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with Children(stop_timeout_s=2.0) as children:
            for name in ("sitl", "autopilot"):
                children.start(name, SLEEPER, tmp_path / f"{name}.log")
            pids = list(children.pids.values())
            assert all(_alive(p) for p in pids)
            raise RuntimeError("boom")
    assert _all_gone(pids)


def test_a_child_that_exits_is_reported_with_its_log(tmp_path):
    with Children() as children:
        children.start("autopilot", [sys.executable, "-c",
                                     "import sys; print('no config', file=sys.stderr); sys.exit(1)"],
                       tmp_path / "autopilot.log")
        deadline = time.monotonic() + 10
        with pytest.raises(ChildExited) as info:
            while time.monotonic() < deadline:
                children.check()
                time.sleep(0.02)
    assert str(info.value) == f"autopilot exited with code 1, see {tmp_path / 'autopilot.log'}"
    assert "no config" in (tmp_path / "autopilot.log").read_text()


def test_stop_escalates_to_sigterm_and_sigkill(tmp_path):
    ignore_int = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                  "print('ready', flush=True); time.sleep(60)")
    ignore_all = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                  "signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); "
                  "time.sleep(60)")
    children = Children(stop_timeout_s=0.5)
    children.start("stubborn", [sys.executable, "-c", ignore_int], tmp_path / "a.log")
    children.start("deaf", [sys.executable, "-c", ignore_all], tmp_path / "b.log")
    # both say "ready" once their handlers are in (no fixed sleep: a loaded machine may
    # take longer to start Python)
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    deadline = time.monotonic() + 20
    while not all("ready" in log.read_text() for log in logs):
        assert time.monotonic() < deadline, "the children never installed their handlers"
        time.sleep(0.02)
    codes = children.stop()
    assert codes == {"stubborn": -signal.SIGTERM, "deaf": -signal.SIGKILL}
    assert children.stop() == codes   # idempotent


# ------------------------------------------------------------- Children in a parent
# Each parent script starts with SIGINT as a terminal gives it: a suite started as a
# background job inherits it ignored (bash does that), and the parent would never see it.
PARENT = textwrap.dedent("""
    import signal; signal.signal(signal.SIGINT, signal.default_int_handler)
    import sys, time
    from pathlib import Path
    from gcs_scripts.spawn import Children, raise_on_termination
    raise_on_termination()
    mode, out = sys.argv[1], Path(sys.argv[2])
    with Children(stop_timeout_s=2.0) as children:
        for name in ("sitl", "autopilot"):
            children.start(name, [sys.executable, "-c", "import time; time.sleep(60)"],
                           out / f"{name}.log")
        print(" ".join(str(p) for p in children.pids.values()), flush=True)
        if mode == "raise":
            raise RuntimeError("the parent failed")
        time.sleep(60)
""")


def _start_parent(tmp_path, mode):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script), mode, str(tmp_path)], cwd=PROJECT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = parent.stdout.readline()
    pids = [int(p) for p in line.split()]
    assert len(pids) == 2, parent.stderr.read()
    if mode == "sleep":
        assert all(_alive(p) for p in pids)
    return parent, pids


def test_children_die_when_the_parent_raises(tmp_path):
    parent, pids = _start_parent(tmp_path, "raise")
    assert parent.wait(timeout=20) == 1
    assert "the parent failed" in parent.stderr.read()
    assert _all_gone(pids)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_children_die_when_the_parent_is_signalled(tmp_path, sig):
    parent, pids = _start_parent(tmp_path, "sleep")
    time.sleep(0.3)   # inside time.sleep(60)
    parent.send_signal(sig)
    code = parent.wait(timeout=20)
    assert code != 0
    assert _all_gone(pids)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_children_die_even_when_the_parent_is_killed(tmp_path):
    parent, pids = _start_parent(tmp_path, "sleep")
    parent.kill()
    parent.wait(timeout=10)
    assert _all_gone(pids)


# ------------------------------------------------------------------ command lines
@pytest.mark.parametrize("module", ["gcs_scripts.fly_circle", "gcs_scripts.upload_mission"])
def test_help_works(module):
    out = subprocess.run([sys.executable, "-m", module, "--help"], cwd=PROJECT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout and "--connect" in out.stdout


def test_fly_circle_defaults_and_arguments(tmp_path):
    args = fly_circle.parse_args([])
    assert args.spawn and args.connect is None
    assert (args.laps, args.sensors, args.seed) == (3, "rtk", 0)
    assert args.mission == PROJECT / "config" / "missions" / "circle.waypoints"
    assert args.out.parent == Path("runs") and args.out.name.endswith("Z")
    args = fly_circle.parse_args(["--connect", "udpin:0.0.0.0:14541", "--laps", "2", "--sensors",
                                  "rtk", "--seed", "7", "--out", str(tmp_path), "--timeout", "30"])
    assert not args.spawn and args.connect == "udpin:0.0.0.0:14541"
    assert (args.laps, args.sensors, args.seed, args.out, args.timeout) == (2, "rtk", 7, tmp_path, 30.0)
    with pytest.raises(SystemExit):
        fly_circle.parse_args(["--connect", "udp:x:1", "--spawn"])
    with pytest.raises(SystemExit):
        fly_circle.parse_args(["--laps", "0"])
    with pytest.raises(SystemExit):
        fly_circle.parse_args(["--sensors", "lidar"])


def test_spawned_children_get_the_documented_command_lines(tmp_path):
    args = fly_circle.parse_args(["--sensors", "rtk", "--seed", "4", "--out", str(tmp_path)])
    (sitl_name, sitl), (ap_name, ap) = fly_circle.child_commands(args)
    assert (sitl_name, ap_name) == ("sitl", "autopilot")
    assert sitl == [sys.executable, "-m", "sitl", "--sensors", "rtk", "--seed", "4",
                    "--truth", str(tmp_path / "truth.csv"),
                    "--stage-times", str(tmp_path / "sitl_stages.json"),
                    "--hold-disarmed-after", "3"]
    assert ap == [sys.executable, "-m", "autopilot", "--params", str(tmp_path / "params.txt"),
                  "--stage-times", str(tmp_path / "autopilot_stages.json"),
                  "--log", str(tmp_path / "onboard")]


def _free_instance() -> int:
    """An instance N whose simulator and script ports (4560+N, 14540+N) are both free."""
    for n in range(3000, 3500):
        if not fly_circle.ports_in_use(n):
            return n
    pytest.skip("no free port pair")


def test_instance_n_is_passed_to_both_children(tmp_path):
    args = fly_circle.parse_args(["--instance", "2", "--out", str(tmp_path)])
    (_, sitl), (_, ap) = fly_circle.child_commands(args)
    assert sitl[sitl.index("--instance") + 1] == "2"
    assert ap == [sys.executable, "-m", "autopilot", "--instance", "2",
                  "--params", str(tmp_path / "params.txt"),
                  "--stage-times", str(tmp_path / "autopilot_stages.json"),
                  "--log", str(tmp_path / "onboard")]


def test_a_taken_simulator_port_stops_the_flight_before_it_starts(tmp_path, capsys):
    # GIVEN another simulator of instance N bound to its port
    n = _free_instance()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind(("127.0.0.1", 4560 + n))
        assert fly_circle.ports_in_use(n) == [4560 + n]
        # WHEN a flight of the same instance is started THEN it refuses, spawning nothing
        code = fly_circle.main(["--instance", str(n), "--out", str(tmp_path / "run"),
                                "--mission", str(_mission_file(tmp_path))])
    assert code == 1
    err = capsys.readouterr().err
    assert f"UDP port {4560 + n} already in use" in err and "--instance" in err
    assert not (tmp_path / "run" / "sitl.log").exists()


# ----------------------------------------------------------------------- missions
CENTRE_LAT, CENTRE_LON, HOME_ALT = 47.397742, 8.545594, 488.0
ENTRY_LAT, ENTRY_LON, _ = pymap3d.ned2geodetic(10.0, 0.0, 0.0, CENTRE_LAT, CENTRE_LON, HOME_ALT)


def _mission_file(tmp_path) -> Path:
    rows = [  # seq current frame command p1 p2 p3 p4 x y z autocontinue
        (0, 1, 0, 16, 0, 0, 0, 0, CENTRE_LAT, CENTRE_LON, HOME_ALT),
        (1, 0, 3, 22, 0, 0, 0, 0, ENTRY_LAT, ENTRY_LON, 5.0),
        (2, 0, 2, 178, 1, 3.1416, -1, 0, 0, 0, 0),
        (3, 0, 3, 16, 0, 0, 0, 0, ENTRY_LAT, ENTRY_LON, 5.0),
        (4, 0, 3, 18, 1, 0, 10.0, 0, CENTRE_LAT, CENTRE_LON, 5.0),
        (5, 0, 3, 16, 0, 0, 0, 0, ENTRY_LAT, ENTRY_LON, 5.02),
        (6, 0, 3, 21, 0, 0, 0, 0, ENTRY_LAT, ENTRY_LON, 0.0),
    ]
    path = tmp_path / "circle.waypoints"
    path.write_text("QGC WPL 110\n" + "".join("\t".join(str(v) for v in r) + "\t1\n" for r in rows))
    return path


def test_row_zero_is_not_uploaded_and_the_rest_is_renumbered(tmp_path):
    items = upload_mission.rows_to_upload(upload_mission.load_mission(_mission_file(tmp_path)))
    assert [it.seq for it in items] == [0, 1, 2, 3, 4, 5]
    assert [it.command for it in items] == [22, 178, 16, 18, 16, 21]
    msg = upload_mission.mission_item_int(items[3], 1, 1)
    assert (msg.x, msg.y, msg.z) == (round(CENTRE_LAT * 1e7), round(CENTRE_LON * 1e7), 5.0)
    assert msg.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT and msg.current == 0
    assert upload_mission.mission_item_int(items[0], 1, 1).current == 1


def test_circle_mission_gets_the_laps_and_the_papers_climb(tmp_path):
    rows = upload_mission.load_mission(_mission_file(tmp_path))
    prepared = fly_circle.prepare_circle_mission(rows, 4)
    loiter, after = prepared.items[prepared.loiter_seq], prepared.items[prepared.loiter_seq + 1]
    assert prepared.loiter_seq == 3 and loiter.param1 == 4.0
    # 0.001 m/s for 20 s a lap, above the loiter's altitude
    assert after.z == pytest.approx(5.0 + 4 * 0.02)
    assert rows[4].param1 == 1.0 and rows[5].z == 5.02   # the file's rows are untouched


def test_a_mission_without_a_circle_is_refused(tmp_path):
    rows = upload_mission.load_mission(_mission_file(tmp_path))
    with pytest.raises(upload_mission.MissionUploadError, match="one LOITER_TURNS"):
        fly_circle.prepare_circle_mission(rows[:4], 3)


# ------------------------------------------------------------------ fake autopilot
class FakeAutopilot(threading.Thread):
    """The autopilot's side of the GCS link as docs/mavlink_interface.md pins it, on a
    simulated clock running ~20x real time: mission upload, arming (refused while the
    'estimator starts'), MISSION_START, then takeoff, the loiter item's circle, the
    next waypoint, land, disarm; writes the truth file (reference + `truth_offset`)."""

    STEP_S = 0.004   # sensor frame
    LAP_S = 8.0

    def __init__(self, gcs_port, truth_path=None, arm_rejections=2,
                 mission_result=mavlink.MAV_MISSION_ACCEPTED, truth_offset=(0.02, 0.0, 0.0)):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=1,
                                               source_component=1)
        self.truth_path, self.arm_rejections = truth_path, arm_rejections
        self.mission_result, self.truth_offset = mission_result, truth_offset
        self.stop_event = threading.Event()
        self.items, self.count = {}, None
        self.armed, self.t0, self.done = False, None, False
        self.origin = (CENTRE_LAT, CENTRE_LON, HOME_ALT)
        self.current, self.landed = 0, mavlink.MAV_LANDED_STATE_ON_GROUND
        self.truth_rows = []
        self.gcs_heartbeats = 0
        self.takeoff = None   # (start, height, land start) of a NAV_TAKEOFF flight

    # the flight ---------------------------------------------------------------------
    def plan(self):
        items = [self.items[i] for i in range(self.count)]
        seqs = {it.command: it.seq for it in items}
        loiter = items[seqs[mavlink.MAV_CMD_NAV_LOITER_TURNS]]
        after = items[loiter.seq + 1]
        cn, ce, _ = pymap3d.geodetic2ned(loiter.x * 1e-7, loiter.y * 1e-7, HOME_ALT, *self.origin)
        self.centre, self.radius, self.turns = (cn, ce), loiter.param3, loiter.param1
        self.h, self.climb = loiter.z, after.z - loiter.z
        self.seq_takeoff, self.seq_loiter = seqs[mavlink.MAV_CMD_NAV_TAKEOFF], loiter.seq
        self.seq_after, self.seq_land = after.seq, seqs[mavlink.MAV_CMD_NAV_LAND]
        self.t_circle = 3.0
        self.t_after = self.t_circle + self.turns * self.LAP_S
        self.t_land = self.t_after + 1.0
        self.t_down = self.t_land + 2.0

    def reference(self, t):
        """(seq, NED) of the reference `t` s after MISSION_START."""
        cn, ce = self.centre
        if t < 2.0:
            return self.seq_takeoff, (cn + self.radius, ce, -self.h * t / 2.0)
        if t < self.t_circle:
            return self.seq_takeoff + 2, (cn + self.radius, ce, -self.h)
        if t < self.t_after:
            tau = t - self.t_circle
            a = 2 * math.pi * tau / self.LAP_S
            return self.seq_loiter, (cn + self.radius * math.cos(a), ce + self.radius * math.sin(a),
                                     -(self.h + self.climb * tau / (self.t_after - self.t_circle)))
        a = 2 * math.pi * self.turns
        end = (cn + self.radius * math.cos(a), ce + self.radius * math.sin(a))
        top = self.h + self.climb
        if t < self.t_land:
            return self.seq_after, (*end, -top)
        return self.seq_land, (*end, -top * max(0.0, 1 - (t - self.t_land) / 2.0))

    # the link -----------------------------------------------------------------------
    def handle(self, m, now):
        c = self.conn.mav
        kind = m.get_type()
        if kind == "HEARTBEAT":
            self.gcs_heartbeats += 1
        elif kind == "MISSION_COUNT":
            self.count, self.items = m.count, {}
            c.mission_request_int_send(255, 190, 0, 0)
        elif kind == "MISSION_ITEM_INT":
            self.items[m.seq] = m
            if m.seq + 1 < self.count:
                c.mission_request_int_send(255, 190, m.seq + 1, 0)
            else:
                c.mission_ack_send(255, 190, self.mission_result, 0)
        elif kind == "COMMAND_LONG":
            result = mavlink.MAV_RESULT_UNSUPPORTED
            if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
                if self.arm_rejections > 0:
                    self.arm_rejections -= 1
                    result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                else:
                    self.armed, result = True, mavlink.MAV_RESULT_ACCEPTED
                    # said at start-up (lost if no one listened yet) and again on arming
                    c.statustext_send(mavlink.MAV_SEVERITY_INFO, b"estimator: fake")
            elif m.command == mavlink.MAV_CMD_MISSION_START and self.armed:
                self.plan()
                self.t0, result = now, mavlink.MAV_RESULT_ACCEPTED
            elif m.command == mavlink.MAV_CMD_NAV_TAKEOFF and self.armed:
                # PX4: param7 is the altitude AMSL
                self.takeoff = (now, m.param7 - HOME_ALT, None)
                result = mavlink.MAV_RESULT_ACCEPTED
            elif m.command == mavlink.MAV_CMD_NAV_LAND and self.takeoff is not None:
                self.takeoff = (*self.takeoff[:2], now)
                result = mavlink.MAV_RESULT_ACCEPTED
            c.command_ack_send(m.command, result)

    def run(self):
        c = self.conn.mav
        now, k, next_hb = 0.0, 0, 0.0
        c.statustext_send(mavlink.MAV_SEVERITY_INFO, b"estimator: fake")
        while not self.stop_event.is_set():
            while (m := self.conn.recv_msg()) is not None:
                if m.get_type() != "BAD_DATA":
                    self.handle(m, now)
            if time.monotonic() >= next_hb:
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if self.armed else 0)
                c.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                 4 << 16 | 4 << 24, 4 if self.armed else 3)
                next_hb = time.monotonic() + 0.2
            seq, ref = self.reference_at(now)
            # Velocity as the real autopilot sends it (the report interpolates with it)
            vel = [(a - b) / 2e-3 for a, b in zip(self.reference_at(now + 1e-3)[1],
                                                   self.reference_at(now - 1e-3)[1])]
            ms = int(round(now * 1000))
            self.truth_rows.append((now, [r + o for r, o in zip(ref, self.truth_offset)], self.armed))
            if k % 5 == 0:   # 50 Hz telemetry
                if seq != self.current:
                    self.current = seq
                    c.mission_current_send(seq)
                c.position_target_local_ned_send(ms, mavlink.MAV_FRAME_LOCAL_NED, 0, *ref,
                                                 *vel, 0, 0, 0, 0, 0)
                c.local_position_ned_send(ms, *ref, *vel)
                landed = mavlink.MAV_LANDED_STATE_ON_GROUND
                if self.t0 is not None and 0 < now - self.t0 < self.t_down:
                    landed = mavlink.MAV_LANDED_STATE_IN_AIR
                if self.takeoff is not None:
                    c.global_position_int_send(ms, 0, 0, 0, int(-ref[2] * 1000), 0, 0, 0, 0)
                    t_land = self.takeoff[2]
                    if t_land is None or now - t_land < 2.0:
                        landed = mavlink.MAV_LANDED_STATE_IN_AIR
                    elif self.armed and now - t_land > 2.5:
                        self.armed = False
                if landed != self.landed:
                    self.landed = landed
                    c.extended_sys_state_send(0, landed)
                if self.t0 is not None and self.armed and now - self.t0 > self.t_down + 0.5:
                    self.armed = False
                    self.write_truth()
                time.sleep(0.001)
            if k % 250 == 0:  # 1 Hz
                lat, lon, alt = self.origin
                c.gps_global_origin_send(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0)
                c.extended_sys_state_send(0, self.landed)
                c.mission_current_send(self.current)
                if self.armed:
                    c.home_position_send(int(CENTRE_LAT * 1e7), int(CENTRE_LON * 1e7),
                                         int(HOME_ALT * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
                for name, value in ((b"SAT_FRAC", 0.0), (b"CYC_P50", 80.0), (b"CYC_P99", 120.0),
                                    (b"CYC_MAX", 400.0)):
                    c.named_value_float_send(ms, name, value)
            now, k = round(now + self.STEP_S, 6), k + 1

    def reference_at(self, now):
        """(seq, NED) of the reference at wall time `now`."""
        if self.takeoff is not None:
            return 0, self.takeoff_reference(now)
        return (0, (10.0, 0.0, 0.0)) if self.t0 is None else self.reference(now - self.t0)

    def takeoff_reference(self, now):
        start, height, land = self.takeoff
        up = height * min(1.0, (now - start) / 2.0)
        if land is not None:
            up *= max(0.0, 1.0 - (now - land) / 2.0)
        return (0.0, 0.0, -up)

    def write_truth(self):
        if self.truth_path is None:
            return
        header = ("time_s,east_m,north_m,up_m,v_east_m_s,v_north_m_s,v_up_m_s,qw,qx,qy,qz,"
                  "p_rad_s,q_rad_s,r_rad_s,lat_deg,lon_deg,alt_m,omega1_rad_s,omega2_rad_s,"
                  "omega3_rad_s,omega4_rad_s,armed")
        lines = [header]
        for t, (n, e, d), armed in self.truth_rows:
            lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *self.origin)
            w = 620.0 if armed else 0.0
            lines.append(",".join(repr(float(v)) for v in (
                t, e, n, -d, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, lat, lon, alt, w, w, w, w, int(armed))))
        Path(self.truth_path).write_text("\n".join(lines) + "\n")
        self.done = True

    def stop(self):
        self.stop_event.set()
        self.join(timeout=10)
        self.conn.close()


@pytest.fixture
def fake_autopilot():
    started = []

    def start(**kwargs):
        port = _free_udp_port()
        fake = FakeAutopilot(port, **kwargs)
        fake.start()
        started.append(fake)
        return fake, f"udpin:127.0.0.1:{port}"
    yield start
    for fake in started:
        fake.stop()


def test_upload_mission_prints_the_ack(tmp_path, fake_autopilot, capsys):
    fake, url = fake_autopilot()
    assert upload_mission.main([str(_mission_file(tmp_path)), "--connect", url]) == 0
    assert "MAV_MISSION_ACCEPTED" in capsys.readouterr().out
    assert sorted(fake.items) == [0, 1, 2, 3, 4, 5]
    assert fake.items[0].command == mavlink.MAV_CMD_NAV_TAKEOFF   # the file's row 1


def test_upload_mission_refusal_exits_non_zero_naming_the_result(tmp_path, fake_autopilot, capsys):
    _, url = fake_autopilot(mission_result=mavlink.MAV_MISSION_INVALID_PARAM3)
    assert upload_mission.main([str(_mission_file(tmp_path)), "--connect", url]) == 1
    assert capsys.readouterr().err.strip() == "mission upload refused: MAV_MISSION_INVALID_PARAM3"


def test_upload_mission_without_an_autopilot_says_no_heartbeat(tmp_path, capsys):
    url = f"udpin:127.0.0.1:{_free_udp_port()}"
    assert upload_mission.main([str(_mission_file(tmp_path)), "--connect", url, "--timeout", "0.5"]) == 1
    assert capsys.readouterr().err.strip() == "no heartbeat within 0.5 s"


def test_fly_circle_flies_a_fake_autopilot_and_reports(tmp_path, fake_autopilot, capsys,
                                                         keep_signal_handlers):
    # GIVEN an autopilot whose vehicle flies its reference exactly, 2 cm north of it
    out = tmp_path / "run"
    fake, url = fake_autopilot(truth_path=tmp_path / "truth.csv")
    code = fly_circle.main(["--connect", url, "--laps", "2", "--out", str(out), "--mission",
                            str(_mission_file(tmp_path)), "--truth", str(tmp_path / "truth.csv"),
                            "--timeout", "60"])
    stdout = capsys.readouterr().out
    assert code == 0, stdout
    # THEN the mission went up as the fake expects it, with 2 laps and the paper's climb
    assert fake.items[3].param1 == 2.0 and fake.items[4].z == pytest.approx(5.04)
    assert fake.gcs_heartbeats > 0
    # and the report finds the 2 cm
    report = json.loads((out / "report.json").read_text())
    assert report["rms_error_m"]["x"] == pytest.approx(0.02, abs=5e-4)
    # (the 50 Hz reference, interpolated with its velocity, is exact to well below this)
    sag = 10.0 * (2 * math.pi / FakeAutopilot.LAP_S * 0.02) ** 2 / 8
    assert report["rms_error_m"]["y"] < 2 * sag and report["rms_error_m"]["z"] < 1e-4
    assert report["rms_error_steady_m"]["x"] == pytest.approx(0.02, abs=5e-4)
    assert report["radial_rms_m"]["radial"] == pytest.approx(0.02 / math.sqrt(2), abs=5e-4)
    assert report["radial_rms_m"]["height"] < 1e-4
    assert report["estimator_rms_error_m"]["x"] == pytest.approx(0.02, abs=5e-4)
    assert report["circle"]["laps_flown"] == pytest.approx(2.0, abs=0.01)
    assert report["circle"]["segment"] == "mission+geometry"
    assert report["autopilot_cycle_us"] == {"p50": 80.0, "p99": 120.0, "max": 400.0}
    assert report["estimator"] == "fake"
    assert report["peak_rotor_speed_rad_s"] == 620.0
    assert report["sim_time_s"] > 20 and report["real_time_factor"] > 1
    assert report["seed"] is None and report["laps"] == 2
    assert report["config"]["controller"]["lqr"]["Q_diag"][0] == 10.0
    # progress lines, and the table at the end
    assert "mission item 3: NAV_LOITER_TURNS" in stdout and "lap 2" in stdout
    assert "RMS error, circle" in stdout
    assert (out / "tracking.png").stat().st_size > 10000
    # the tlog holds what was received, and mavlogdump reads it
    dump = subprocess.run([sys.executable, str(Path(sys.executable).parent / "mavlogdump.py"),
                           "--types", "POSITION_TARGET_LOCAL_NED", str(out / "flight.tlog")],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MAVLINK20": "1"})
    assert dump.returncode == 0, dump.stderr
    assert dump.stdout.count("POSITION_TARGET_LOCAL_NED") > 1000


def test_fly_circle_reports_a_failing_child_and_stops_the_other(tmp_path, capsys, keep_signal_handlers):
    crash = [sys.executable, "-c", "import sys; print('bad config', file=sys.stderr); sys.exit(1)"]
    sitl_pid_file = tmp_path / "sitl.pid"
    sitl = _sleeper_writing_pid(sitl_pid_file)
    out = tmp_path / "run"
    code = fly_circle.main(["--out", str(out), "--mission", str(_mission_file(tmp_path))],
                           commands=[("sitl", sitl), ("autopilot", crash)],
                           listen=f"udpin:127.0.0.1:{_free_udp_port()}")
    assert code == 1
    assert capsys.readouterr().err.strip() == \
        f"autopilot exited with code 1, see {out / 'autopilot.log'}"
    assert "bad config" in (out / "autopilot.log").read_text()
    deadline = time.monotonic() + 10
    while not sitl_pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _all_gone([int(sitl_pid_file.read_text())])


def test_fly_circle_without_heartbeat_fails_and_stops_the_children(tmp_path, capsys, monkeypatch,
                                                                   keep_signal_handlers):
    monkeypatch.setattr(fly_circle, "HEARTBEAT_TIMEOUT_S", 0.5)
    pid_files = [tmp_path / "a.pid", tmp_path / "b.pid"]
    commands = [(name, _sleeper_writing_pid(f)) for name, f in zip(("sitl", "autopilot"), pid_files)]
    code = fly_circle.main(["--out", str(tmp_path / "run"), "--mission", str(_mission_file(tmp_path))],
                           commands=commands, listen=f"udpin:127.0.0.1:{_free_udp_port()}")
    assert code == 1
    assert capsys.readouterr().err.strip() == "no heartbeat within 0.5 s"
    pids = [int(f.read_text()) for f in pid_files if f.exists()]
    assert _all_gone(pids)


FLY_PARENT = textwrap.dedent("""
    import signal; signal.signal(signal.SIGINT, signal.default_int_handler)
    import sys
    from gcs_scripts import fly_circle
    out, mission, port, pid_dir = sys.argv[1:5]
    sleeper = "import os, time; open(os.path.join({!r}, str(os.getpid())), 'w'); time.sleep(60)"
    commands = [(n, [sys.executable, "-c", sleeper.format(pid_dir)]) for n in ("sitl", "autopilot")]
    sys.exit(fly_circle.main(["--out", out, "--mission", mission], commands=commands,
                             listen=f"udpin:127.0.0.1:{port}"))
""")


@pytest.mark.parametrize("sig, code, message", [(signal.SIGINT, 130, "interrupted"),
                                                 (signal.SIGTERM, 143, "stopped by signal 15")])
def test_fly_circle_stops_its_children_when_signalled(tmp_path, sig, code, message):
    # GIVEN fly_circle waiting for a heartbeat that never comes, with two children
    script, pid_dir = tmp_path / "fly.py", tmp_path / "pids"
    script.write_text(FLY_PARENT)
    pid_dir.mkdir()
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path / "run"),
                               str(_mission_file(tmp_path)), str(_free_udp_port()), str(pid_dir)],
                              cwd=PROJECT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while len(list(pid_dir.iterdir())) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    pids = [int(p.name) for p in pid_dir.iterdir()]
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    # WHEN it is signalled THEN it says so, exits non-zero, and the children are gone
    parent.send_signal(sig)
    _, err = parent.communicate(timeout=20)
    assert parent.returncode == code
    assert err.strip().splitlines()[-1] == message
    assert _all_gone(pids)


def test_the_example_takes_off_to_three_metres_and_lands(fake_autopilot, capsys):
    from gcs_scripts import example_takeoff_land
    fake, url = fake_autopilot()
    example_takeoff_land.main(url)
    out = capsys.readouterr().out
    assert "at 3 m, landing" in out and "landed and disarmed" in out
    assert fake.takeoff[1] == pytest.approx(3.0, abs=1e-3) and not fake.armed
