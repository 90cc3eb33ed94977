"""Several vehicles: the fleet script's mission move, and two vehicles flying side by side
from one script while one ground-station port sees both (PX4 SITL's instance scheme)."""
import json
import signal
import threading

import pymap3d
import pytest

from autopilot.links.mavlink import mavlink as M, mavutil
from gcs_scripts import fly_fleet
from gcs_scripts.upload_mission import load_mission, rows_to_upload
from tests.stack import free_udp_port

HOME = (47.397742, 8.545594, 488.0)
CIRCLE = fly_fleet.fly_circle.DEFAULT_MISSION
# Circle RMS error (rms_error_m.xyz, radial_rms_m.radial) [m] of each vehicle, measured in
# this file's fleet flight (perfect sensors, vehicle i seed i, EKF). Deterministic: two
# flights gave the same truth.csv per vehicle and these figures to every digit; vehicle 0
# is test_e2e_flight.py's one lap to the byte. Checked +-FIGURE_REL (two-sided); the
# failure message prints the measured figures. Re-measure with
#   .venv/bin/python -m pytest tests/test_gcs_fleet.py -k side_by_side -x -q
FLEET_RMS_M = [(0.001459, 0.001147), (0.002397, 0.002114)]   # (3.04, 2.33), (2.98, 2.06)
# mm before the EKF was told its sensors ([tuning.perfect])
FIGURE_REL = 0.2


def test_move_mission_keeps_every_offset_from_home_about_the_new_start():
    # GIVEN the circle mission (drawn about its row-0 home) and a start 25 m East, 3 m North
    rows = load_mission(CIRCLE)
    items = rows_to_upload(rows)
    start = tuple(float(v) for v in pymap3d.enu2geodetic(25.0, 3.0, 0.0, *HOME))
    # WHEN it is moved there
    moved = fly_fleet.move_mission(items, HOME, start)
    # THEN every global item keeps its East/North offset (to a millimetre) and altitude,
    # the other items are untouched, and the original items are not changed
    assert len(moved) == len(items)
    for old, new in zip(items, moved):
        assert (new.command, new.frame, new.z, new.param1, new.param3) == \
            (old.command, old.frame, old.z, old.param1, old.param3)
        if old.frame in fly_fleet.GLOBAL_FRAMES and (old.x, old.y) != (0.0, 0.0):
            before = pymap3d.geodetic2enu(old.x, old.y, HOME[2], *HOME)[:2]
            after = pymap3d.geodetic2enu(new.x, new.y, start[2], *start)[:2]
            assert after == pytest.approx(before, abs=1e-3)
            assert new.y > old.y          # moved East
        else:
            assert (new.x, new.y) == (old.x, old.y)
    assert items[2].y == pytest.approx(HOME[1])   # the loiter centre as in the file


class _Listener(threading.Thread):
    """A ground station on one UDP port (as 14550): the system ids it hears from."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        self.systems = {}
        self.running = True

    def run(self):
        while self.running:
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and m.type == M.MAV_TYPE_QUADROTOR:
                self.systems[m.get_srcSystem()] = m.autopilot

    def stop(self):
        self.running = False
        self.join(2.0)
        self.conn.close()


def test_two_vehicles_fly_side_by_side_from_one_script(tmp_path):
    # GIVEN two instances on free ports, both autopilots also sending to one shared
    # ground-station port (the 14550 of the instance scheme) where a listener waits
    shared = free_udp_port()
    listener = _Listener(shared)
    listener.start()
    argv = ["--vehicles", "2", "--laps", "1", "--out", str(tmp_path), "--timeout", "180"]
    args = fly_fleet.parse_args(argv)
    commands, listen = [], []
    for i in range(2):
        sim_port, script_port = free_udp_port(), free_udp_port()
        (_, sitl), (_, autopilot) = fly_fleet.child_commands(args, i, tmp_path / f"vehicle_{i}")
        commands.append([("sitl", sitl + ["--port", str(sim_port)]),
                         ("autopilot", autopilot + [
                             "--sim", f"udp:127.0.0.1:{sim_port}",
                             "--gcs", f"udpout:127.0.0.1:{script_port}",
                             "--gcs", f"udpout:127.0.0.1:{shared}"])])
        listen.append(f"udpin:127.0.0.1:{script_port}")
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    try:
        # WHEN the fleet script flies them
        code = fly_fleet.main(argv, commands=commands, listen=listen)
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
        listener.stop()
    # THEN both took off, flew their circle and landed, each about its own start
    assert code == 0
    reports = [json.loads((tmp_path / f"vehicle_{i}" / "report.json").read_text())
               for i in range(2)]
    measured = [(r["rms_error_m"]["xyz"], r["radial_rms_m"]["radial"]) for r in reports]
    assert measured == [pytest.approx(v, rel=FIGURE_REL) for v in FLEET_RMS_M], \
        f"measured FLEET_RMS_M = {[tuple(round(x, 6) for x in v) for v in measured]}"
    # AND they stood 25 m apart, East-West (the simulator's instance spacing)
    starts = []
    for i in range(2):
        with open(tmp_path / f"vehicle_{i}" / "truth.csv") as f:
            header = f.readline().strip().split(",")
            first = dict(zip(header, map(float, f.readline().split(","))))
        starts.append((first["lat_deg"], first["lon_deg"], first["alt_m"]))
    e, n, _ = pymap3d.geodetic2enu(*starts[1], *starts[0])
    assert (e, n) == pytest.approx((25.0, 0.0), abs=1e-3)
    # AND the one ground-station port heard both, told apart by system id, both PX4
    assert listener.systems == {1: M.MAV_AUTOPILOT_PX4, 2: M.MAV_AUTOPILOT_PX4}
