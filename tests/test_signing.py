# test_signing.py - MAVLink 2 signing on the ground-station links (issue 11, Build item 6)
"""A signed ground station flies; an unsigned, wrong-key or replaying one cannot.

Through the processes (``stack.Stack``): the autopilot gets ``--signing-key FILE``; the
Stack's pymavlink GcsClient signs with ``gcs.conn.setup_signing(key)`` and watches. The
hostile packets come from a socket of their own (``Raw``) with the ground station's
system and component ids, to the autopilot's link: a udpout link answers its
destination, so any reply still reaches the watcher. Nothing waits out a window to see
a refusal: a signed barrier (REQUEST_MESSAGE of HEARTBEAT, sent after the packet under
test, on the same autopilot socket, so served after it) is answered first, and what the
refused packet would have caused (its COMMAND_ACK, a PARAM_VALUE for every link, an
armed HEARTBEAT: each written before the barrier's ACK, or sent at once on a change)
is then known not to have come.

The spec relied on: mavlink.io "Message Signing" (mavlink-devguide
en/guide/message_signing.md): a stream is (link id, system, component); a packet not
newer than its stream's last is refused; unsigned packets are refused but those the
system allows (RADIO_STATUS in the spec and in PX4's mavlink_sign_control.cpp);
SETUP_SIGNING with an all-zero key and timestamp 0 disables signing (common.xml).
"""
from __future__ import annotations

import hashlib
import os
import re
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients import MAVPROXY_MODULES, MavProxy, Tap
from stack import (GCS_COMPID, GCS_SYSID, PROJECT, Stack, free_udp_port, mavlink as M,
                   wait_until)
from autopilot.links import signing
from autopilot.links.gcs_link import GcsLinks

KEY = bytes.fromhex("5d8f0c1b7a2e4f6093a1b2c3d4e5f60718293a4b5c6d7e8f90a1b2c3d4e5f607")
WRONG_KEY = hashlib.sha256(b"not the key").digest()
PASSPHRASE = "correct-horse-battery-staple"
ARM, REQUEST_MESSAGE = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_REQUEST_MESSAGE
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
#: SHA-256("abc"), the FIPS 180-2 example (Appendix B.1): a passphrase's key by hand
SHA256_ABC = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def write_key_file(path: Path, line: str, mode: int = 0o600) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    os.write(fd, (line + "\n").encode())
    os.close(fd)
    os.chmod(path, mode)       # whatever the umask took away
    return path


def sign(conn, key: bytes) -> None:
    """Sign what `conn` (a pymavlink connection) sends and check what it receives."""
    conn.setup_signing(key, sign_outgoing=True)


class Raw:
    """Packets from a socket of their own, as the ground station (255/190) would send
    them, to the autopilot's link the watcher `gcs` listens on."""

    def __init__(self, gcs, key: bytes | None = None, link_id: int = 7):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = gcs.vehicle_address
        self.mav = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.sent = 0
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = signing.timestamp_now()

    def send(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.write(data)
        return data

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)
        self.sent += 1

    def arm(self) -> bytes:
        return self.send(self.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))

    def close(self) -> None:
        self.sock.close()


def barrier(gcs) -> float:
    """A signed REQUEST_MESSAGE(HEARTBEAT), answered: everything sent to the autopilot's
    link before it has been served. Returns the wall time it was sent."""
    since = time.monotonic()
    assert gcs.command_once(REQUEST_MESSAGE, [M.MAVLINK_MSG_ID_HEARTBEAT]) == \
        M.MAV_RESULT_ACCEPTED
    return since


def vehicle_heartbeat(gcs, timeout_s: float = 3.0):
    """The vehicle's next HEARTBEAT (1 Hz, and at once on arming or disarming)."""
    return gcs.wait("HEARTBEAT", timeout_s, lambda m: m.type == M.MAV_TYPE_QUADROTOR)


def armed_since(gcs, since: float) -> bool:
    """Whether any vehicle HEARTBEAT from wall time `since` on, up to and including the
    next one to come, had the armed bit (an arming sends one at once, and the vehicle
    disarms by itself 10 s simulated later, ~1.3 s of wall clock in lockstep)."""
    vehicle_heartbeat(gcs)
    return any(m.base_mode & ARMED for m in gcs.messages("HEARTBEAT", since)
               if m.type == M.MAV_TYPE_QUADROTOR)


def signed_flag(msg) -> bool:
    """The packet's own header says signed (MAVLink 2 incompat flag 0x01)."""
    return bool(msg.get_msgbuf()[2] & M.MAVLINK_IFLAG_SIGNED)


def exit_counters(log: str) -> dict[str, int]:
    """The signing and malformed-input counters of the autopilot's exit line."""
    line = [ln for ln in log.splitlines() if "frames repeated" in ln][-1]
    return {name: int(re.search(rf"{name} (\d+)", line).group(1))
            for name in ("gcs", "unsigned refused", "bad signatures", "replayed")}


# --------------------------------------------------------------------- the key file
def test_a_passphrase_gives_its_sha256_as_mavproxy_derives_it_and_hex_gives_itself(tmp_path):
    from MAVProxy.modules.mavproxy_signing import SigningModule
    # GIVEN a passphrase file, and a file of the 64 hex digits of its SHA-256
    phrase = write_key_file(tmp_path / "phrase.key", "abc")
    hex_file = write_key_file(tmp_path / "hex.key", SHA256_ABC.upper())
    # THEN both give the same key: FIPS 180-2's digest of "abc", which is also what
    # MAVProxy's `signing key abc` signs with
    assert signing.load_key(phrase) == signing.load_key(hex_file) == bytes.fromhex(SHA256_ABC)
    assert SigningModule.passphrase_to_key(None, "abc") == bytes.fromhex(SHA256_ABC)
    # AND surrounding blanks and the newline are not part of the passphrase
    spaced = write_key_file(tmp_path / "spaced.key", "  abc\t")
    assert signing.load_key(spaced) == bytes.fromhex(SHA256_ABC)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620])
def test_a_key_file_open_to_the_group_or_others_is_refused(tmp_path, mode):
    path = write_key_file(tmp_path / "signing.key", KEY.hex(), mode)
    # WHEN it is loaded
    with pytest.raises(signing.SigningKeyError) as refused:
        signing.load_key(path)
    # THEN the error says what to do, as ssh does, and never shows the key
    assert f"chmod 600 {path}" in str(refused.value) and f"{mode:04o}" in str(refused.value)
    assert KEY.hex() not in str(refused.value)


@pytest.mark.parametrize("content", ["", "\n\n", "one\ntwo\n"])
def test_a_key_file_without_exactly_one_line_is_refused(tmp_path, content):
    path = tmp_path / "signing.key"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(signing.SigningKeyError, match="must hold one line"):
        signing.load_key(path)


def test_a_saved_key_is_0600_from_its_creation_and_replaces_the_old_one(tmp_path):
    # GIVEN an old key file, and a umask that would leave a new file world-readable
    path = write_key_file(tmp_path / "signing.key", WRONG_KEY.hex())
    old_umask = os.umask(0o022)
    try:
        # WHEN a key is saved over it
        signing.save_key(path, KEY)
    finally:
        os.umask(old_umask)
    # THEN the file holds its 64 hex digits, mode 0600, and no temporary file is left
    assert path.read_text() == KEY.hex() + "\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["signing.key"]
    assert signing.load_key(path) == KEY


# ------------------------------------------------------------- the links in-process
@pytest.fixture
def signed_links():
    """GcsLinks with KEY on two udpout links, and a ground-station socket for each."""
    stations = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for s in stations:
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
    links = GcsLinks([f"udpout:127.0.0.1:{s.getsockname()[1]}" for s in stations],
                     system_id=1, signing_key=KEY)
    links.send(links.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0))
    links.flush()
    peers = [s.recvfrom(4096)[1] for s in stations]   # each link's address
    yield links, stations, peers
    links.close()
    for s in stations:
        s.close()


def drain(links, want: int = 1, timeout_s: float = 2.0) -> list:
    """Every message the handlers would get, polled until `want` of them came (a poll
    drains each link: what was sent before is in by then, loopback delivers at once)."""
    got, deadline = [], time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        got += [m for _, m in links.poll()]
        time.sleep(0.002)
    return got


def gcs_encoder(key: bytes | None, link_id: int = 3) -> M.MAVLink:
    mav = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = link_id, signing.timestamp_now()
    return mav


def heartbeat_of_gcs(mav) -> bytes:
    return mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)


def test_only_signed_messages_and_unsigned_radio_status_reach_the_handlers(signed_links):
    links, stations, peers = signed_links
    signed, unsigned = gcs_encoder(KEY), gcs_encoder(None)
    # WHEN a ground station sends an unsigned HEARTBEAT (what the datalink failsafe
    # counts), an unsigned RADIO_STATUS, then a signed HEARTBEAT
    stations[0].sendto(heartbeat_of_gcs(unsigned), peers[0])
    stations[0].sendto(unsigned.radio_status_encode(200, 190, 0, 0, 0, 0, 0).pack(unsigned),
                       peers[0])
    stations[0].sendto(heartbeat_of_gcs(signed), peers[0])
    got = drain(links, want=2)
    # THEN the handlers get RADIO_STATUS (the spec's exception) and the signed HEARTBEAT
    # only: an unsigned HEARTBEAT never keeps the datalink alive
    assert [(m.get_type(), m.get_signed()) for m in got] == \
        [("RADIO_STATUS", False), ("HEARTBEAT", True)]
    assert (links.unsigned_refused, links.bad_signatures, links.replayed,
            links.malformed) == (1, 0, 0, 0)


def test_a_packet_replayed_on_another_link_is_refused_there_too(signed_links):
    links, stations, peers = signed_links
    # GIVEN a signed HEARTBEAT taken on link 0
    packet = heartbeat_of_gcs(gcs_encoder(KEY))
    stations[0].sendto(packet, peers[0])
    assert [m.get_type() for m in drain(links)] == ["HEARTBEAT"]
    # WHEN the same bytes come again on link 0 and on link 1 (one stream table for all
    # links, as PX4 shares its signing streams), then a newer signed one on link 1
    stations[0].sendto(packet, peers[0])
    stations[1].sendto(packet, peers[1])
    stations[1].sendto(heartbeat_of_gcs(gcs_encoder(KEY, link_id=4)), peers[1])
    got = drain(links)
    # THEN both copies are refused as replays, and the new packet is taken
    assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].get_link_id() == 4
    assert (links.replayed, links.bad_signatures, links.unsigned_refused) == (2, 0, 0)


def test_a_forged_packet_far_ahead_does_not_lock_its_stream_out(signed_links):
    links, stations, peers = signed_links
    honest = gcs_encoder(KEY, link_id=3)
    forger = gcs_encoder(WRONG_KEY, link_id=3)          # the same stream, the wrong key
    forger.signing.timestamp = honest.signing.timestamp + 100 * 24 * 3600 * 100_000
    # WHEN a packet of the honest stream's (link id, system, component), 100 days
    # ahead, with a signature that does not check, comes first
    stations[0].sendto(heartbeat_of_gcs(forger), peers[0])
    stations[0].sendto(heartbeat_of_gcs(honest), peers[0])
    got = drain(links)
    # THEN it is refused as a bad signature and the honest packet after it is still
    # taken (pymavlink 2.4.50 alone records the forged timestamp before it checks the
    # signature: the honest stream would be "old" for 100 days)
    assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].get_signed()
    assert (links.bad_signatures, links.replayed) == (1, 0)


def test_outgoing_packets_are_signed_with_rising_timestamps_in_the_order_written(signed_links):
    links, stations, peers = signed_links
    reader = M.MAVLink(None)
    reader.signing.secret_key = KEY
    reader.signing.allow_unsigned_callback = lambda mav, msg_id: False
    # WHEN a reply is queued before a message for every link (as a COMMAND_ACK before
    # the STATUSTEXT its command caused), and both are flushed
    links.reply(links.links[0], links.mav.command_ack_encode(ARM, 0, 0, 0, GCS_SYSID,
                                                             GCS_COMPID))
    links.send(links.mav.statustext_encode(M.MAV_SEVERITY_INFO, b"Armed"))
    links.flush()
    msgs = []
    while len(msgs) < 2:
        msgs += reader.parse_buffer(stations[0].recvfrom(4096)[0]) or []
    # THEN a receiver holding the key takes both (it refuses a packet not newer than
    # the one before it): signed, in the order queued, their timestamps rising
    assert [m.get_type() for m in msgs] == ["COMMAND_ACK", "STATUSTEXT"]
    assert all(m.get_signed() for m in msgs)
    stamps = [int.from_bytes(bytes(m.get_msgbuf()[-12:-6]), "little") for m in msgs]
    assert stamps[0] < stamps[1]
    # AND the timestamp is the wall clock's (10 us since 2015-01-01), not behind it
    assert stamps[0] >= signing.timestamp_now() - 100_000 * 60


# ------------------------------------------------------------ through the processes
@pytest.fixture(scope="module")
def signed_vehicle(tmp_path_factory):
    """sitl + autopilot with --signing-key (64 hex digits), the watcher signing with the
    key, the estimator healthy, disarmed."""
    tmp = tmp_path_factory.mktemp("signed")
    key_file = write_key_file(tmp / "vehicle.key", KEY.hex())
    with Stack(tmp, truth=False, autopilot_args=["--signing-key", str(key_file)]) as stack:
        sign(stack.gcs.conn, KEY)
        stack.wait_healthy()
        yield stack
    assert stack.exit_codes == {"autopilot": 0, "sitl": 0}, stack.log("autopilot")


def test_a_signed_ground_station_arms_disarms_and_sets_a_parameter(signed_vehicle):
    gcs = signed_vehicle.gcs
    # WHEN the signed watcher arms and disarms
    # THEN both are accepted, and the vehicle's HEARTBEAT (sent at once) shows each
    armed_at = time.monotonic()
    assert gcs.command_once(ARM, [1.0]) == M.MAV_RESULT_ACCEPTED
    gcs.seen_or_wait("HEARTBEAT", armed_at, 3.0,
                     lambda m: m.type == M.MAV_TYPE_QUADROTOR and m.base_mode & ARMED)
    disarmed_at = time.monotonic()
    assert gcs.command_once(ARM, [0.0]) == M.MAV_RESULT_ACCEPTED
    gcs.seen_or_wait("HEARTBEAT", disarmed_at, 3.0,
                     lambda m: m.type == M.MAV_TYPE_QUADROTOR and not m.base_mode & ARMED)
    # AND sets a parameter
    try:
        assert gcs.param_set("MIS_TAKEOFF_ALT", 3.5).param_value == pytest.approx(3.5)
        # THEN the vehicle holds it (read back)
        assert gcs.param_read("MIS_TAKEOFF_ALT").param_value == pytest.approx(3.5)
    finally:
        gcs.param_set("MIS_TAKEOFF_ALT", 2.5)
    # AND what it heard from the vehicle was signed with the key (its parser checks)
    assert gcs.bad_data == 0


def test_an_unsigned_ground_station_cannot_arm_or_change_a_parameter(signed_vehicle):
    gcs = signed_vehicle.gcs
    before = gcs.param_read("MIS_TAKEOFF_ALT").param_value
    spoof = Raw(gcs)     # unsigned, with the ground station's own ids
    try:
        # WHEN it sends an ARM and a PARAM_SET (the vehicle is armable: the signed
        # watcher's arm above was accepted the same way)
        since = time.monotonic()
        spoof.arm()
        spoof.send(spoof.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", before + 3.0,
                                              M.MAV_PARAM_TYPE_REAL32))
        barrier(gcs)
        # THEN neither is answered, nor echoed to the links, and nothing changed
        assert not [m for m in gcs.messages("COMMAND_ACK", since) if m.command == ARM]
        assert not [m for m in gcs.messages("PARAM_VALUE", since)
                    if m.param_id == "MIS_TAKEOFF_ALT"]
        assert not armed_since(gcs, since)
        assert gcs.param_read("MIS_TAKEOFF_ALT").param_value == before
    finally:
        spoof.close()


def test_a_wrong_key_cannot_arm(signed_vehicle):
    gcs = signed_vehicle.gcs
    intruder = Raw(gcs, key=WRONG_KEY)
    try:
        # WHEN a ground station signing with another key sends an ARM
        since = time.monotonic()
        intruder.arm()
        barrier(gcs)
        # THEN it is not answered and the vehicle stays disarmed
        assert not [m for m in gcs.messages("COMMAND_ACK", since) if m.command == ARM]
        assert not armed_since(gcs, since)
    finally:
        intruder.close()


def test_a_replayed_signed_arm_is_refused(signed_vehicle):
    gcs = signed_vehicle.gcs
    station = Raw(gcs, key=KEY, link_id=9)
    try:
        # GIVEN a signed ARM taken (answered by its ACK), then a signed disarm
        captured = station.arm()
        ack = gcs.wait("COMMAND_ACK", 3.0, lambda m: m.command == ARM)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert gcs.command_once(ARM, [0.0]) == M.MAV_RESULT_ACCEPTED
        # WHEN the ARM's bytes are sent again, as captured
        replayed_at = time.monotonic()
        station.write(captured)
        barrier(gcs)
        # THEN the copy is not answered and the vehicle stays disarmed
        assert not [m for m in gcs.messages("COMMAND_ACK", replayed_at) if m.command == ARM]
        assert not armed_since(gcs, replayed_at)
    finally:
        station.close()


def test_unsigned_heartbeats_do_not_keep_the_datalink_alive(signed_vehicle):
    gcs = signed_vehicle.gcs
    assert gcs.param_set("COM_DL_LOSS_T", 5.0).param_value == 5.0    # PX4's minimum
    spoof = Raw(gcs)
    next_beat = 0.0

    def unsigned_heartbeat_twice_a_second():    # an idle hook of the watcher
        nonlocal next_beat
        if time.monotonic() >= next_beat:
            spoof.send(spoof.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID,
                                                  0, 0, M.MAV_STATE_ACTIVE))
            next_beat = time.monotonic() + 0.5
    try:
        # GIVEN the ground station's signed HEARTBEAT seen (the datalink is up)
        last_signed = time.monotonic()        # it cannot be heard before this
        gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                               M.MAV_STATE_ACTIVE)
        barrier(gcs)
        # WHEN from then on its HEARTBEATs come unsigned, twice a second
        gcs.idle_hooks.append(unsigned_heartbeat_twice_a_second)
        # THEN the datalink is lost COM_DL_LOSS_T after the signed one (wall clock; a
        # loaded machine may add the loop's poll and scheduling: 3 s allowed, as the
        # datalink flight test does)
        text = gcs.wait("STATUSTEXT", 5.0 + 3.0, lambda m: m.text.startswith("Datalink lost"))
        took_s = time.monotonic() - last_signed
        assert 5.0 <= took_s <= 5.0 + 3.0, took_s
        assert text.text == "Datalink lost"         # on the ground: said, no action
        assert spoof.sent >= 8                      # the unsigned ones did come
    finally:
        if unsigned_heartbeat_twice_a_second in gcs.idle_hooks:
            gcs.idle_hooks.remove(unsigned_heartbeat_twice_a_second)
        spoof.close()
        # back to the module's state: the datalink up, and not lost again meanwhile
        gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                               M.MAV_STATE_ACTIVE)
        gcs.param_set("COM_DL_LOSS_T", 300.0)


def test_refusals_are_counted_apart_in_the_exit_line_and_the_key_is_never_printed(tmp_path):
    # GIVEN an autopilot with a key (no simulator: the ground-station link is enough)
    key_file = write_key_file(tmp_path / "vehicle.key", KEY.hex())
    stack = Stack(tmp_path, truth=False, start_sim=False,
                  autopilot_args=["--signing-key", str(key_file)])
    with stack:
        gcs = stack.gcs
        sign(gcs.conn, KEY)
        unsigned, wrong, replayer = Raw(gcs), Raw(gcs, key=WRONG_KEY), Raw(gcs, key=KEY)
        try:
            # WHEN 3 unsigned, 2 wrong-key and 1 replayed packet come, and one bad CRC
            for _ in range(3):
                unsigned.arm()
            for _ in range(2):
                wrong.arm()
            replayer.write(replayer.arm())
            junk = bytearray(M.MAVLink(None).heartbeat_encode(6, 8, 0, 0, 0).pack(
                M.MAVLink(None, srcSystem=GCS_SYSID)))
            junk[-1] ^= 0xFF
            unsigned.write(bytes(junk))
            barrier(gcs)
        finally:
            for raw in (unsigned, wrong, replayer):
                raw.close()
    # THEN the exit line counts each kind apart, exactly
    log = stack.log("autopilot")
    assert exit_counters(log) == {"gcs": 1, "unsigned refused": 3, "bad signatures": 2,
                                  "replayed": 1}
    # AND the key is in no line the autopilot wrote (the key file's name is)
    assert KEY.hex() not in log.lower() and f"signing on (key file {key_file})" in log


def test_a_key_file_open_to_others_stops_the_start(tmp_path):
    # GIVEN a key file as a plain `echo KEY > FILE` leaves it (umask 022)
    key_file = write_key_file(tmp_path / "vehicle.key", PASSPHRASE, 0o644)
    # WHEN the autopilot is started with it
    run = subprocess.run(
        [sys.executable, "-m", "autopilot", "--signing-key", str(key_file),
         "--params", str(tmp_path / "params.txt"),
         "--sim", f"udp:127.0.0.1:{free_udp_port()}",
         "--gcs", f"udpout:127.0.0.1:{free_udp_port()}"],
        cwd=PROJECT, capture_output=True, text=True, timeout=60)
    # THEN it exits 2 before any link opens, saying how to fix it, the key unsaid
    assert run.returncode == 2, run.stderr
    assert f"open to others (mode 0644): run chmod 600 {key_file}" in run.stderr
    assert "ground stations" not in run.stderr        # the start line: links opened
    assert PASSPHRASE not in run.stderr + run.stdout


def test_setup_signing_enables_signing_and_an_all_zero_one_disables_it(tmp_path):
    key_file = tmp_path / signing.KEY_FILE_NAME     # beside the parameter file
    ahead = signing.timestamp_now() + 3600 * 100_000     # an hour ahead
    # GIVEN an autopilot without a key (signing off: every link trusted)
    with Stack(tmp_path, truth=False, start_sim=False) as stack:
        gcs = stack.gcs
        # WHEN SETUP_SIGNING gives an all-zero key with a timestamp (no secret), or a
        # timestamp past the 48-bit field (2^64 - 1: pymavlink could not pack the next
        # packet: the loop would raise)
        since = time.monotonic()
        gcs.mav.setup_signing_send(1, 0, [0] * 32, 1)
        gcs.mav.setup_signing_send(1, 0, list(KEY), 2 ** 64 - 1)
        # THEN both are refused, said, and signing stays off: unsigned commands answered
        assert gcs.command_once(REQUEST_MESSAGE, [0]) == M.MAV_RESULT_ACCEPTED
        assert [t for t in gcs.statustexts(since) if t.startswith("Signing")] == \
            ["Signing setup refused: zero key", "Signing setup refused: timestamp"]
        assert not key_file.exists()
        # WHEN an unsigned SETUP_SIGNING gives a key an hour ahead of the clock (as
        # MAVProxy's `signing setup` sends it: unsigned, then signs itself)
        since = time.monotonic()
        gcs.mav.setup_signing_send(1, 0, list(KEY), ahead)
        sign(gcs.conn, KEY)
        # THEN it says so, signed, and signs from then on with timestamps from `ahead` on
        enabled = gcs.wait("STATUSTEXT", 3.0, lambda m: m.text == "Signing enabled")
        assert enabled.get_signed()                   # checked with the key
        stamp = int.from_bytes(bytes(enabled.get_msgbuf()[-12:-6]), "little")
        assert ahead <= stamp < ahead + 100_000 * 60
        # AND the key file is written: 0600, the key's 64 hex digits
        assert key_file.read_text() == KEY.hex() + "\n"
        assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
        # AND an unsigned command is refused now, and an unsigned SETUP_SIGNING too
        spoof = Raw(gcs)
        try:
            marked = time.monotonic()
            spoof.send(spoof.mav.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 0, 0, 0, 0,
                                                     0, 0, 0))
            spoof.send(spoof.mav.setup_signing_encode(1, 0, [0] * 32, 0))
            spoof.send(spoof.mav.setup_signing_encode(1, 0, list(WRONG_KEY), 1))
            barrier(gcs)
            assert len(gcs.messages("COMMAND_ACK", marked)) == 1     # the barrier's
            assert key_file.read_text() == KEY.hex() + "\n"
            assert "Signing disabled" not in gcs.statustexts(marked)
        finally:
            spoof.close()
        # WHEN a signed SETUP_SIGNING with an all-zero key and timestamp 0 comes (the
        # watcher then stops signing and checking, as MAVProxy's `signing remove` does)
        gcs.mav.setup_signing_send(1, 1, [0] * 32, 0)
        gcs.conn.disable_signing()
        # THEN signing is off: said unsigned, the key file removed, unsigned commands taken
        disabled = gcs.wait("STATUSTEXT", 3.0, lambda m: m.text == "Signing disabled")
        assert signed_flag(enabled) and not signed_flag(disabled)
        assert not key_file.exists()
        assert gcs.command_once(REQUEST_MESSAGE, [0]) == M.MAV_RESULT_ACCEPTED
        texts = gcs.statustexts(since)
    assert texts.count("Signing enabled") == 1 and texts.count("Signing disabled") == 1
    assert KEY.hex() not in stack.log("autopilot").lower()


def test_a_key_set_by_setup_signing_is_in_force_after_a_restart(tmp_path):
    # GIVEN a key set by SETUP_SIGNING (written beside the parameter file)
    with Stack(tmp_path, truth=False, start_sim=False) as stack:
        stack.gcs.mav.setup_signing_send(1, 1, list(KEY), 0)
        stack.gcs.wait("STATUSTEXT", 3.0, lambda m: m.text == "Signing enabled")
    assert (tmp_path / "signing.key").read_text() == KEY.hex() + "\n"
    # WHEN the autopilot starts again with that parameter file, without --signing-key
    again = Stack(tmp_path, truth=False, start_sim=False)
    with again:
        gcs = again.gcs
        # THEN signing is on from the start: an unsigned command is refused, a signed
        # one taken
        spoof = Raw(gcs)
        try:
            marked = time.monotonic()
            spoof.send(spoof.mav.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 0, 0, 0, 0,
                                                     0, 0, 0))
            sign(gcs.conn, KEY)
            barrier(gcs)
            assert len(gcs.messages("COMMAND_ACK", marked)) == 1
        finally:
            spoof.close()
    assert exit_counters(again.log("autopilot"))["unsigned refused"] == 1
    assert f"signing on (key file {tmp_path / 'signing.key'})" in again.log("autopilot")


# -------------------------------------------------------------------------- MAVProxy
def test_mavproxy_arms_with_the_passphrase_and_cannot_without_it(tmp_path):
    # GIVEN an autopilot whose key file holds a passphrase, and MAVProxy (its signing
    # module loaded, no key yet) behind a tap that records what it sends
    key_file = write_key_file(tmp_path / "vehicle.key", PASSPHRASE)
    mp = MavProxy(tmp_path / "mavproxy", modules=(*MAVPROXY_MODULES, "signing"))
    tap = Tap(mp.port)
    try:
        with Stack(tmp_path, extra_gcs_urls=[tap.url],
                   autopilot_args=["--signing-key", str(key_file)]) as stack:
            gcs = stack.gcs
            sign(gcs.conn, signing.key_from_passphrase(PASSPHRASE))
            mp.start(stack)
            mp.expect(r"online system 1", 20.0)      # it reads signed packets unchecked
            stack.wait_healthy()
            # WHEN MAVProxy without the key sends `arm throttle` (through the tap: once
            # recorded it has gone on to the autopilot)
            sent_at = time.monotonic()
            since = mp.send("arm throttle")
            wait_until(lambda: bool(tap.commands(ARM, sent_at)), 10.0, "MAVProxy's ARM",
                       poll=lambda: gcs.recv(0.02))
            assert not signed_flag(tap.commands(ARM, sent_at)[0])
            barrier(gcs)
            # THEN the vehicle stays disarmed and MAVProxy got no answer
            assert not armed_since(gcs, sent_at)
            assert "COMPONENT_ARM_DISARM" not in mp.output(since)
            # WHEN it is given the passphrase (`signing key PASSPHRASE`) and arms again
            mp.command(f"signing key {PASSPHRASE}", r"Setup signing key")
            sent_at = time.monotonic()
            since = mp.send("arm throttle")
            # THEN it is accepted, signed: the vehicle arms
            assert mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: (\w+)", 10.0,
                             since).group(1) == "ACCEPTED"
            assert signed_flag(tap.commands(ARM, sent_at)[0])
            gcs.seen_or_wait("HEARTBEAT", sent_at, 5.0,
                             lambda m: m.type == M.MAV_TYPE_QUADROTOR and m.base_mode & ARMED)
    finally:
        mp.close_stdin()
        tap.close()
    # AND the autopilot counted MAVProxy's unsigned packets (its first ARM, its
    # HEARTBEATs before the key) and no bad signature
    counters = exit_counters(stack.log("autopilot"))
    assert counters["unsigned refused"] >= 1 and counters["bad signatures"] == 0
    assert PASSPHRASE not in stack.log("autopilot")
