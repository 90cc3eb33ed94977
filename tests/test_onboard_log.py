"""The autopilot's onboard log (issue 13, part 5): ``python -m autopilot --log DIR``.

Pure parts first (the framing of the simulator link's bytes, the folder's sets and what
the cap deletes), then the log with its writer thread in-process (rotation, the cap, a
write cut short), then through the processes: a lockstep flight whose log holds what was
flown, both ways, on both links; a kill -9 mid-flight (the newest files end on a whole
record, within a second of the kill); a folder that cannot be written (exit 2 at start).
"""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import pytest

from stack import PROJECT, Stack, free_udp_port, wait_until, mavlink as M
from test_serial_link import BAUD, NullModem   # the pty cable of the serial link's tests
from autopilot.links.gcs_link import GcsLinks
from autopilot.links.mavlink import encoder, mavutil
from autopilot import onboard_log
from gcs_scripts.spawn import ChildExited
from autopilot.onboard_log import (RECEIVED, SENT, Framer, LogConfig, OnboardLog,
                                   OnboardLogError, scan_sets, set_file_name, sets_to_delete)
from hilwire import Encoder

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
GCS_HEARTBEATS = 3


def _frame(enc: Encoder, t_us: int) -> list[bytes]:
    """A simulator frame's packets as ``sitl`` sends them (GPS, sensors, truth last)."""
    return [enc.hil_gps(t_us, 3, 473977420, 85455940, 488000, 50, 80, 0, 0, 0, 0, 0, 12),
            enc.hil_sensor(t_us, 0.1, -0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.0, 0.4, 955.0,
                           0.0, 488.0, 20.0, 0x1FFF),
            enc.hil_state_quaternion(t_us, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 473977420,
                                     85455940, 488000, 0, 0, 0, 0, 0, 0, 0, -1000)]


MAX_RECORD_BYTES = 8 + 280      # a timestamp and the longest MAVLink 2 packet


def read_tlog(path: Path, torn_tail: bool = False) -> list:
    """Every message of a tlog, read by pymavlink; asserts that every record is whole (no
    BAD_DATA, and the records add up to the file's size), or with `torn_tail` all but
    less than one record at the end."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (m := log.recv_match()) is not None:
        out.append(m)
    log.close()
    assert [m for m in out if m.get_type() == "BAD_DATA"] == [], path
    rest = path.stat().st_size - sum(8 + len(m.get_msgbuf()) for m in out)
    assert 0 <= rest < MAX_RECORD_BYTES if torn_tail else rest == 0, (path, rest)
    return out


def _no_mavlink20() -> dict:
    """The environment a user runs mavlogdump.py in (pymavlink finds MAVLink 2 itself)."""
    return {k: v for k, v in os.environ.items() if k != "MAVLINK20"}


# ----------------------------------------------------------------------- framing
def test_a_datagram_is_split_into_its_packets_as_sent():
    # GIVEN a simulator frame: three packets in one datagram
    packets = _frame(Encoder(1, 51), 4000)
    # WHEN the framer splits the datagram
    framer = Framer()
    got = framer.split(b"".join(packets))
    # THEN it gives each packet byte for byte, and pymavlink reads each as its message
    assert got == packets and framer.dropped == 0
    parser = M.MAVLink(None)
    assert [parser.decode(bytearray(p)).get_type() for p in got] == \
        ["HIL_GPS", "HIL_SENSOR", "HIL_STATE_QUATERNION"]


def test_a_datagram_with_a_bad_packet_or_a_torn_tail_keeps_only_whole_packets():
    gps, sensor, truth = _frame(Encoder(1, 51), 8000)
    # GIVEN a datagram whose first packet's checksum is wrong (one payload bit flipped)
    bad = bytearray(gps)
    bad[12] ^= 0x01
    framer = Framer()
    # THEN that packet is skipped by its length and the rest kept
    assert framer.split(bytes(bad) + sensor) == [sensor]
    assert framer.dropped == len(gps)
    # GIVEN a datagram cut short in its last packet, and one with junk first
    # THEN the whole packets before the cut are kept; junk loses the datagram's framing
    assert framer.split(sensor + truth[:-5]) == [sensor]
    assert framer.split(b"\x00junk" + sensor) == []
    assert framer.dropped == len(gps) + len(truth) - 5 + 5 + len(sensor)


@pytest.mark.parametrize("chunk", [1, 2, 7, 64, 1000])
def test_a_stream_gives_the_same_packets_whatever_its_reads_and_steps_over_noise(chunk):
    # GIVEN a serial stream of three frames, with line noise (a stray 0xFD among it)
    # before the first and between two
    enc = Encoder(1, 51)
    frames = [_frame(enc, 4000 * k) for k in range(1, 4)]
    noise = b"\x13\xfd\x40\x00\x77"
    stream = noise + b"".join(frames[0]) + noise + b"".join(frames[1] + frames[2])
    # WHEN it comes in reads of `chunk` bytes
    framer = Framer(stream=True)
    got = []
    for i in range(0, len(stream), chunk):
        got += framer.split(stream[i:i + chunk])
    # THEN the packets are the frames' and only the noise is dropped
    assert got == [p for frame in frames for p in frame]
    assert framer.dropped == 2 * len(noise)


# ---------------------------------------------------------------- the folder's sets
def test_the_cap_deletes_the_oldest_sets_never_the_current_one():
    # GIVEN sets 3..6 of 100, 100, 100 and 50 bytes, set 6 being written
    sizes = {3: 100, 4: 100, 5: 100, 6: 50}
    # THEN a 260-byte cap deletes 3 only (350 - 100 = 250 fits); 100 bytes deletes all but
    # the current one; 350 deletes nothing
    assert sets_to_delete(sizes, 260, current=6) == [3]
    assert sets_to_delete(sizes, 100, current=6) == [3, 4, 5]
    assert sets_to_delete(sizes, 350, current=6) == []


def test_only_files_named_as_the_log_names_them_count_as_sets(tmp_path):
    # GIVEN a folder with two sets of the log and things that are not
    start = datetime(2025, 1, 31, 12, 0, 0, tzinfo=timezone.utc)
    for sequence, link, size in ((7, "sim", 300), (7, "gcs0", 20), (12, "sim", 5)):
        (tmp_path / set_file_name(sequence, start, link)).write_bytes(bytes(size))
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "00001-flight.tlog").write_bytes(bytes(9))
    (tmp_path / set_file_name(99, start, "sim")).mkdir()
    # THEN only the two sets are found, with their files' total sizes
    sets = scan_sets(tmp_path)
    assert set_file_name(7, start, "sim") == "00007-2025-01-31_12-00-00-sim.tlog"
    assert {s: one.size for s, one in sets.items()} == {7: 320, 12: 5}
    assert sorted(p.name for p in sets[7].paths) == [
        "00007-2025-01-31_12-00-00-gcs0.tlog", "00007-2025-01-31_12-00-00-sim.tlog"]


def test_limits_that_do_not_fit_are_refused(tmp_path):
    with pytest.raises(ValueError):
        LogConfig(tmp_path, file_bytes=0, max_bytes=10)
    with pytest.raises(ValueError):
        LogConfig(tmp_path, file_bytes=11, max_bytes=10)


# ------------------------------------------------------------ the log, in-process
def test_the_log_rotates_and_keeps_the_newest_records_under_the_cap(tmp_path):
    # GIVEN a log with 2000-byte files and a 5000-byte cap, and an older session's set
    old = tmp_path / set_file_name(0, datetime(2020, 1, 1, tzinfo=timezone.utc), "sim")
    old.write_bytes(bytes(1500))
    log = OnboardLog(LogConfig(tmp_path, file_bytes=2000, max_bytes=5000), ["gcs0", "sim"])
    assert log.first == 1
    # WHEN 10 s of 30 HEARTBEATs a second are logged on gcs0 (29-byte records: 870 bytes
    # a flush), sent and received in turn, and flushed each second of a fake clock
    mav = encoder(1)
    sent = []
    for second in range(10):
        for k in range(30):
            packet = bytes(mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                                0, second, k).pack(mav))
            log.record(0, [packet], sent=k % 2 == 0)
            sent.append((packet, SENT if k % 2 == 0 else RECEIVED))
        log.service(float(second))
    summary = log.close()
    # THEN two flushes fill a file (1740 bytes; a third would pass 2000): sets 1..5; the
    # cap took the old session's set and the oldest of this one, the rest fits 5000 bytes
    sets = scan_sets(tmp_path)
    assert sorted(sets) == [4, 5] and not old.exists()
    assert sum(one.size for one in sets.values()) <= 5000
    assert all(p.stat().st_size <= 2000 for one in sets.values() for p in one.paths)
    assert "sets 00001..00005, 300 records" in summary and "sets deleted 4" in summary
    # AND what is left is the newest records, whole, in order, with their direction
    kept = [m for s in sorted(sets) for m in read_tlog(next(
        p for p in sets[s].paths if p.name.endswith("-gcs0.tlog")))]
    assert [(bytes(m.get_msgbuf()), m._link) for m in kept] == sent[-len(kept):]
    assert len(kept) == 4 * 30
    assert all(read_tlog(p) == [] for one in sets.values() for p in one.paths
               if p.name.endswith("-sim.tlog"))


def test_a_write_cut_short_leaves_the_file_on_a_whole_record(tmp_path):
    # GIVEN a log whose process may not grow a file past 5000 bytes (RLIMIT_FSIZE: the
    # kernel writes up to the limit, then refuses with EFBIG; a full card cuts so too)
    script = """
import resource, signal, sys
from pathlib import Path
from autopilot.links.mavlink import encoder, mavlink as M
from autopilot.onboard_log import LogConfig, OnboardLog
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
log = OnboardLog(LogConfig(Path(sys.argv[1]), 10**6, 10**7), ["gcs0"])
resource.setrlimit(resource.RLIMIT_FSIZE, (5000, resource.RLIM_INFINITY))
mav = encoder(1)
packet = mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(mav)
for second in range(3):          # 100 records of 29 bytes a flush
    log.record(0, [packet] * 100, True)
    log.service(float(second))
print(log.close())
"""
    # WHEN three flushes of 2900 bytes are written (the second and third pass 5000)
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], cwd=PROJECT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    # THEN the two cut writes were undone and said: the file holds the first flush, whole
    (path,) = scan_sets(tmp_path)[0].paths
    assert len(read_tlog(path)) == 100 and path.stat().st_size == 2900
    assert "write errors 2" in done.stdout
    assert "cannot write gcs0's log" in done.stderr


def test_a_stalled_card_makes_the_log_drop_and_count_never_wait(tmp_path, monkeypatch):
    # GIVEN a log whose writer stalls in its first fsync (a card that stops answering),
    # and a backlog limit of 10 kB
    log = OnboardLog(LogConfig(tmp_path, 10**6, 10**7), ["gcs0"])
    card = threading.Event()
    monkeypatch.setattr(onboard_log.os, "fsync", lambda fd: card.wait())
    monkeypatch.setattr(onboard_log, "MAX_BACKLOG_BYTES", 10_000)
    mav = encoder(1)
    packet = mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(mav)
    # WHEN five seconds of 500 records (14.5 kB a second) are logged meanwhile
    for second in range(5):
        log.record(0, [packet] * 500, True)
        log.service(float(second))
    # THEN every flush returned while the writer was stuck; the first second went to it
    # and alone passes the 10 kB backlog, so the four after it were dropped and counted;
    # the writer, freed (os.fsync for the whole process: restored after the test), wrote
    # the first
    assert not card.is_set()
    card.set()
    summary = log.close()
    assert "14500 bytes written, 58000 dropped" in summary, summary
    (path,) = scan_sets(tmp_path)[0].paths
    assert len(read_tlog(path)) == 500


def test_a_torn_last_record_is_read_up_to_it(tmp_path):
    # GIVEN a log of 20 HEARTBEATs, and copies of it cut at every byte of its last record
    # (a power cut before the last fsync, or a kill -9 inside the write: the kernel stops
    # a write between pages for a fatal signal)
    log = OnboardLog(LogConfig(tmp_path / "log", 10**6, 10**6), ["gcs0"])
    mav = encoder(1)
    for k in range(20):
        log.record(0, [mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, k,
                                            0).pack(mav)], True)
    log.close()
    (path,) = scan_sets(tmp_path / "log")[0].paths
    data = path.read_bytes()
    record = len(data) // 20
    for cut in range(1, record):
        torn = tmp_path / f"torn{cut}.tlog"
        torn.write_bytes(data[:-cut])
        # THEN pymavlink reads the 19 whole records and stops there, without BAD_DATA
        assert len(read_tlog(torn, torn_tail=True)) == 19
    # AND so does mavlogdump.py, as a user runs it
    dump = subprocess.run([sys.executable, str(MAVLOGDUMP), str(tmp_path / "torn9.tlog")],
                          capture_output=True, text=True, timeout=120, env=_no_mavlink20())
    assert dump.returncode == 0 and len(dump.stdout.splitlines()) == 19, dump.stderr


def test_a_folder_that_cannot_be_made_is_refused_when_the_log_opens(tmp_path):
    # GIVEN a "folder" under a regular file (refused to root as well, unlike a chmod)
    (tmp_path / "file").write_text("")
    with pytest.raises(OnboardLogError, match="cannot write the onboard log in .*file/logs"):
        OnboardLog(LogConfig(tmp_path / "file" / "logs", 1000, 1000), ["sim"])


# ------------------------------------------------------- the ground-station links' hook
def test_the_ground_station_links_hand_every_packet_written_and_taken_to_the_log():
    # GIVEN two links, a udpout to a ground station and a udpin no client has reached yet,
    # with the log hook set
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(2.0)
    links = GcsLinks([f"udpout:127.0.0.1:{gcs.getsockname()[1]}",
                      f"udpin:127.0.0.1:{free_udp_port()}"], system_id=1)
    logged = []
    links.log = lambda index, packets, sent: logged.append((index, b"".join(packets), sent))
    try:
        # WHEN a HEARTBEAT goes to every link and the ground station sends a command
        heartbeat = links.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                               0, 0, 0)
        links.send(heartbeat)
        links.flush()
        datagram, peer = gcs.recvfrom(2048)
        command = M.MAVLink(None, srcSystem=255).command_long_encode(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        packed = bytes(command.pack(M.MAVLink(None, srcSystem=255)))
        gcs.sendto(packed, peer)
        wait_until(lambda: list(links.poll()), 2.0, "the command to come in")
        # THEN the log got what the udpout link wrote (the bytes the ground station
        # received) and what it took in; nothing as sent on the udpin link, which wrote
        # nothing (pymavlink's udpin has no address to send to before a client is heard)
        assert logged == [(0, datagram, True), (0, packed, False)]
    finally:
        links.close()
        gcs.close()


# --------------------------------------------------------------- through the processes
def _sitl_counts(stack: Stack) -> tuple[int, int, int]:
    """(frames, resends, held) from the simulator's exit line."""
    found = re.search(r"(\d+) frames, .*?resends (\d+), held (\d+)", stack.log("sitl"))
    assert found, stack.log("sitl")[-2000:]
    return int(found[1]), int(found[2]), int(found[3])


def _stop_sitl_first(stack: Stack, cable: NullModem | None = None) -> None:
    """The simulator first (its counts final, every frame it sent already in the
    autopilot's hands), then the autopilot, cleanly (its log closed). Over a serial
    `cable` the last frame may still be on the line when the simulator has exited (the
    cable carries it at its baud): the autopilot is stopped once it has read it."""
    os.kill(stack.children.pids["sitl"], signal.SIGINT)

    def sitl_exited() -> bool:
        try:
            stack.children.check()
        except ChildExited as e:
            assert e.name == "sitl", e
            return True
        return False
    wait_until(sitl_exited, 20.0, "the simulator to exit")
    if cable is not None:
        wait_until(lambda: cable.in_transit(0) == 0, 10.0,
                   "the autopilot to read what the simulator sent")
    assert stack.stop() == {"autopilot": 0, "sitl": 0}


def _log_files(folder: Path) -> dict[str, Path]:
    """{link: path} of the one set in `folder`."""
    (one,) = scan_sets(folder).values()
    return {p.name.rsplit("-", 1)[1].removesuffix(".tlog"): p for p in one.paths}


def test_a_flight_s_log_holds_both_links_both_ways_with_the_counts_flown(tmp_path):
    # GIVEN a lockstep stack whose autopilot logs into a folder
    folder = tmp_path / "onboard"
    t_start = time.time()
    with Stack(tmp_path, autopilot_args=["--log", str(folder)]) as stack:
        gcs = stack.gcs
        commands = []
        send_command_long = gcs.send_command_long
        gcs.send_command_long = lambda command, *a, **k: (commands.append(command),
                                                          send_command_long(command, *a, **k))
        # WHEN it is armed, takes off and hovers, and the ground station then sends its
        # HEARTBEATs and a last command (whose answer says they were all taken in)
        stack.take_off_and_hover()
        for _ in range(GCS_HEARTBEATS):
            gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert gcs.command_once(M.MAV_CMD_REQUEST_MESSAGE,
                                [M.MAVLINK_MSG_ID_AUTOPILOT_VERSION]) == M.MAV_RESULT_ACCEPTED
        _stop_sitl_first(stack)
        frames, resends, held = _sitl_counts(stack)
    t_end = time.time()
    said = stack.log("autopilot")
    files = _log_files(folder)
    # THEN the start line said where: one file per link, set 0
    assert sorted(files) == ["gcs0", "sim"]
    assert f"log {folder}/00000-" in said and "-{gcs0,sim}.tlog" in said
    # AND mavlogdump.py reads every file to its end, record for record as pymavlink does
    logs = {link: read_tlog(path) for link, path in files.items()}
    for link, path in files.items():
        dump = subprocess.run([sys.executable, str(MAVLOGDUMP), str(path)],
                              capture_output=True, text=True, timeout=120,
                              env=_no_mavlink20())
        assert dump.returncode == 0, dump.stderr
        assert len(dump.stdout.splitlines()) == len(logs[link])
    # AND the exit line counts every record the files hold
    records = sum(map(len, logs.values()))
    assert re.search(rf"onboard log {re.escape(str(folder))}: sets 00000..00000, "
                     rf"{records} records", said), said
    assert all(t_start <= m._timestamp <= t_end for log in logs.values() for m in log)

    def of(link: str, kind: str, direction: int) -> list:
        return [m for m in logs[link] if m.get_type() == kind and m._link == direction]

    # AND the simulator link: every frame the simulator sent came in (its resends and
    # held frames too), with its truth, each from the simulator (component 51) ...
    sensors = of("sim", "HIL_SENSOR", RECEIVED)
    assert len(sensors) == frames + resends + held
    assert len({m.time_usec for m in sensors}) == frames
    assert len(of("sim", "HIL_STATE_QUATERNION", RECEIVED)) == len(sensors)
    assert {m.get_srcComponent() for m in sensors} == {51}
    # ... and every frame was answered with its own time, after it, by the autopilot (1, 1)
    answers = of("sim", "HIL_ACTUATOR_CONTROLS", SENT)
    assert {m.time_usec for m in answers} == {m.time_usec for m in sensors}
    latest = None
    for m in logs["sim"]:
        if m.get_type() == "HIL_SENSOR":
            latest = m.time_usec
        elif m.get_type() == "HIL_ACTUATOR_CONTROLS":
            assert m.time_usec == latest and m._link == SENT
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
    assert of("sim", "HEARTBEAT", SENT) and not of("sim", "HIL_SENSOR", SENT)
    # AND mavlogdump's own --link filter finds the answers as the sent ones
    dump = subprocess.run([sys.executable, str(MAVLOGDUMP), "--link", str(SENT), "--types",
                           "HIL_ACTUATOR_CONTROLS", str(files["sim"])],
                          capture_output=True, text=True, timeout=120, env=_no_mavlink20())
    assert len(dump.stdout.splitlines()) == len(answers)
    # AND the ground-station link: its HEARTBEATs and every command came in, from it ...
    assert len(of("gcs0", "HEARTBEAT", RECEIVED)) == GCS_HEARTBEATS
    assert [m.command for m in of("gcs0", "COMMAND_LONG", RECEIVED)] == commands
    assert {m.get_srcSystem() for m in logs["gcs0"] if m._link == RECEIVED} == {255}
    # ... each answered once, and what the ground station received is what was logged as
    # sent, byte for byte and in order (it stopped reading before the autopilot stopped)
    acks = of("gcs0", "COMMAND_ACK", SENT)
    assert [m.command for m in acks] == commands
    got = [bytes(m.get_msgbuf()) for _, m in gcs.received]
    logged = [bytes(m.get_msgbuf()) for m in logs["gcs0"] if m._link == SENT]
    assert len(got) > 100 and logged[:len(got)] == got
    print(f"flight log: {frames} frames (+{resends} resends, {held} held), "
          f"{len(answers)} answers, {records} records, "
          + ", ".join(f"{link} {path.stat().st_size} bytes" for link, path in files.items()))


def test_over_a_serial_line_the_stream_is_logged_packet_by_packet(tmp_path):
    # GIVEN a lockstep stack whose simulator link is a serial line (a pty cable: reads end
    # anywhere in a packet), logging
    folder = tmp_path / "onboard"
    with NullModem(BAUD) as cable:
        with Stack(tmp_path, sim_args=["--link", f"serial:{cable.a}:{BAUD}"],
                   autopilot_args=["--sim", f"serial:{cable.b}:{BAUD}",
                                   "--log", str(folder)]) as stack:
            # WHEN it is flown until healthy, then stopped (the simulator first)
            stack.wait_healthy()
            _stop_sitl_first(stack, cable)
            frames, resends, held = _sitl_counts(stack)
    # THEN every frame's HIL_SENSOR came in whole, every answer went out, and no byte of
    # the stream was left unframed
    sim = read_tlog(_log_files(folder)["sim"])
    received = [m for m in sim if m._link == RECEIVED and m.get_type() == "HIL_SENSOR"]
    assert len(received) == frames + resends + held
    assert {m.time_usec for m in sim if m.get_type() == "HIL_ACTUATOR_CONTROLS"} == \
        {m.time_usec for m in received}
    assert re.search(r"onboard log .*, 0 unframed,", stack.log("autopilot"))


def test_a_kill_9_mid_flight_leaves_whole_records_within_a_second_rotated_and_capped(tmp_path):
    # GIVEN a lockstep stack logging with small limits: 1 MB files, the folder at most
    # 2.5 MB (a lockstep flight logs 80 kB a simulated second, ~0.4 MB a wall second at
    # the ~5x measured here: a new set every ~3 s, one second's records well within a file)
    folder = tmp_path / "onboard"
    file_mb, max_mb = 1.0, 2.5
    with Stack(tmp_path, autopilot_args=["--log", str(folder), "--log-file-mb", str(file_mb),
                                         "--log-max-mb", str(max_mb)]) as stack:
        # WHEN it flies until the folder has rotated past its cap (the deletion comes with
        # a write), 0.9 s more (the kill near the end of a flush period: the most to lose),
        # and is killed (-9)
        stack.take_off_and_hover()
        wait_until(lambda: min(scan_sets(folder)) > 0, 60.0, "the cap to delete a set",
                   poll=lambda: stack.gcs.recv(0.05))
        stack.gcs.collect(0.9)
        os.kill(stack.children.pids["autopilot"], signal.SIGKILL)
        t_kill = time.time()
        stack.stop()
    assert stack.exit_codes["autopilot"] == -signal.SIGKILL
    sets = scan_sets(folder)
    newest = max(sets)
    # THEN the sets left are the newest, numbered without a gap, and fit the cap
    assert sorted(sets) == list(range(min(sets), newest + 1))
    assert sum(one.size for one in sets.values()) <= max_mb * 1e6
    # AND every file reads to its end on whole records, the closed ones each within the
    # file size. The newest may end in a torn record when the kill fell inside the write
    # system call (~0.7 ms of each second here: the kernel stops a write between pages for
    # a fatal signal); readers stop at it (test_a_torn_last_record_is_read_up_to_it)
    for sequence, one in sets.items():
        for path in one.paths:
            read_tlog(path, torn_tail=sequence == newest)
            if sequence != newest:
                assert path.stat().st_size <= file_mb * 1e6
    # AND the newest simulator file ends within a second (wall: a power cut's clock; the
    # flush period) of the kill. Bound 2 s: twice the period, for a loaded 2-core machine
    # (the newest set's files are empty, or torn within their first record, when the kill
    # came between their creation and the first write: then the set before has it)
    sims = [read_tlog(p, torn_tail=sequence == newest) for sequence in sorted(sets)[::-1]
            for p in sets[sequence].paths if p.name.endswith("-sim.tlog")]
    last = next(log for log in sims if log)[-1]._timestamp
    assert 0 <= t_kill - last <= 2.0, t_kill - last
    print(f"kill -9: sets {sorted(sets)}, last record {t_kill - last:.3f} s before the kill")


def test_a_log_folder_that_cannot_be_written_stops_the_start_with_status_2(tmp_path):
    # GIVEN --log under a regular file (root could write a read-only folder)
    (tmp_path / "file").write_text("")
    argv = [sys.executable, "-m", "autopilot", "--sim", f"udp:127.0.0.1:{free_udp_port()}",
            "--gcs", f"udpout:127.0.0.1:{free_udp_port()}", "--params",
            str(tmp_path / "params.txt"), "--log", str(tmp_path / "file" / "logs")]
    # WHEN the autopilot starts
    done = subprocess.run(argv, cwd=PROJECT, capture_output=True, text=True, timeout=60)
    # THEN it stops at once with status 2, naming the folder and why
    assert done.returncode == 2, done.stderr
    assert f"cannot write the onboard log in {tmp_path / 'file' / 'logs'}: Not a directory" \
        in done.stderr
    # AND limits that do not fit are refused before anything starts
    done = subprocess.run(argv[:-2] + ["--log", str(tmp_path), "--log-file-mb", "5",
                                       "--log-max-mb", "1"],
                          cwd=PROJECT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--log-file-mb must be above 0" in done.stderr
