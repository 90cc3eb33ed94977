# test_hilwire_codec.py - the HIL codec against pymavlink 2.4.50: bytes, fields, refusals
"""hilwire's bytes must be pymavlink's bytes, and its fields pymavlink's fields.

The reference is pymavlink's generated common dialect (``msg.pack(mav)``, ``mav.send``,
``mav.decode``) and, for the checksum, pymavlink's pure-Python CRC (``_x25crc_slow``:
pymavlink's own ``x25crc`` is fastcrc here, the same library the codec calls).
Random field values are drawn from pymavlink's field table (types, array lengths).
"""
from __future__ import annotations

import io
import random
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

import hilwire.codec as codec
from hilwire import (BATTERY_STATUS, HEARTBEAT, HIL_ACTUATOR_CONTROLS, HIL_GPS, HIL_SENSOR,
                     HIL_STATE_QUATERNION, TIMESYNC, Decoder, Encoder)
from hilwire.stream import StreamDecoder

# message id -> (pymavlink class, Encoder method)
MESSAGES = {
    HIL_SENSOR: (mavlink.MAVLink_hil_sensor_message, "hil_sensor"),
    HIL_GPS: (mavlink.MAVLink_hil_gps_message, "hil_gps"),
    BATTERY_STATUS: (mavlink.MAVLink_battery_status_message, "battery_status"),
    HIL_STATE_QUATERNION: (mavlink.MAVLink_hil_state_quaternion_message, "hil_state_quaternion"),
    HIL_ACTUATOR_CONTROLS: (mavlink.MAVLink_hil_actuator_controls_message,
                            "hil_actuator_controls"),
    HEARTBEAT: (mavlink.MAVLink_heartbeat_message, "heartbeat"),
    TIMESYNC: (mavlink.MAVLink_timesync_message, "timesync"),
}
IDS = list(MESSAGES)
NAMES = [MESSAGES[i][0].msgname for i in IDS]

_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1),
    "uint16_t": (0, 2**16 - 1), "int16_t": (-2**15, 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
    "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1),
}
_F32_MAX = 3.4028234663852886e38


def _scalar(ftype: str, rng: random.Random, p_zero: float):
    r = rng.random()
    if r < p_zero:
        return 0.0 if ftype == "float" else 0
    if ftype == "float":
        # float32 extremes, non-finite values and plain doubles (rounded on the wire)
        return rng.choice([rng.uniform(-1e4, 1e4), rng.uniform(-1e-3, 1e-3), -_F32_MAX,
                           _F32_MAX, float("inf"), float("-inf"), float("nan"),
                           rng.uniform(-1e4, 1e4)])
    lo, hi = _INT_RANGES[ftype]
    # (small values too: a 64-bit field's payload is then cut inside it)
    return rng.choice([lo, hi, rng.randint(lo, hi), rng.randint(lo, hi),
                       rng.randint(max(lo, 0), min(hi, 2**16))])


def random_fields(cls, rng: random.Random, p_zero: float = 0.3) -> list:
    """Values for `cls`'s fields in XML order, each within its type's range."""
    values = []
    # (pymavlink's fieldtypes are in XML order, its array_lengths in wire order)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths[name]
        if n:
            values.append([_scalar(ftype, rng, p_zero) for _ in range(n)])
        else:
            values.append(_scalar(ftype, rng, p_zero))
    return values


def cases(mid: int, count: int = 300) -> list[list]:
    """Random field sets for message `mid`: with zeros often, so that payloads end in
    zeros of every length; plus all-zero, and 20 with the extension fields zeroed."""
    cls = MESSAGES[mid][0]
    rng = random.Random(mid)
    out = [random_fields(cls, rng, p) for p in (0.0, 0.3, 0.6, 0.9) for _ in range(count // 4)]
    out.append(random_fields(cls, rng, 1.0))                       # payload of one 0 byte
    out += [_zero_extensions(cls, list(values)) for values in out[:20]]
    return out


_EXTENSIONS = {  # the fields after <extensions/> in common.xml
    "HIL_SENSOR": ["id"], "HIL_GPS": ["id", "yaw"],
    "BATTERY_STATUS": ["time_remaining", "charge_state", "voltages_ext", "mode",
                       "fault_bitmask"],
}


def _zero_extensions(cls, values: list) -> list:
    for name in _EXTENSIONS.get(cls.msgname, []):
        i = cls.fieldnames.index(name)
        values[i] = [0] * len(values[i]) if isinstance(values[i], list) else 0
    return values


def f32(x: float) -> bytes:
    """A float as its float32 bit pattern (NaN equals NaN, -0.0 differs from 0.0)."""
    return struct.pack("<f", x)


def assert_same_fields(ours, theirs, cls) -> None:
    assert ours._fields == tuple(cls.fieldnames)
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        a, b = getattr(ours, name), getattr(theirs, name)
        if isinstance(b, list):
            assert len(a) == len(b), name
            pairs = list(zip(a, b))
        else:
            pairs = [(a, b)]
        for x, y in pairs:
            if ftype == "float":
                assert f32(x) == f32(y), (name, x, y)
            else:
                assert x == y and type(x) is int, (name, x, y)


def pymavlink_packet(cls, values, seq=0, sysid=1, compid=1, signed=False) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = 1
    return cls(*values).pack(mav)


def reference_crc(data: bytes, crc_extra: int | None = None) -> int:
    c = mavlink._x25crc_slow(data)
    if crc_extra is not None:
        c.accumulate(bytes([crc_extra]))
    return c.crc


def reframe(packet: bytes, payload: bytes | None = None, flags: int | None = None,
            crc_extra: int | None = None) -> bytes:
    """`packet` with another payload / incompat flags, its length and CRC made right
    (with the message's crc_extra unless `crc_extra` is given)."""
    mid = packet[7]
    payload = packet[10:-2] if payload is None else payload
    head = bytearray(packet[:10])
    head[1] = len(payload)
    if flags is not None:
        head[2] = flags
    extra = MESSAGES[mid][0].crc_extra if crc_extra is None else crc_extra
    body = bytes(head) + payload
    return body + struct.pack("<H", reference_crc(body[1:], extra))


# ---------------------------------------------------------------- the checksum

def test_crc_matches_the_crc16_mcrf4xx_check_value():
    # GIVEN the catalogue's check input for CRC-16/MCRF4XX, WHEN checksummed,
    # THEN it gives its check value 0x6F91
    assert codec.crc16(b"123456789", 0xFFFF) == 0x6F91


def test_crc_equals_pymavlinks_pure_python_x25crc_on_random_data():
    # GIVEN random byte strings of 0..300 bytes and random running CRC values
    crc = codec.crc16
    rng = random.Random(7)
    for _ in range(2000):
        data = rng.randbytes(rng.randint(0, 300))
        init = rng.choice([0xFFFF, rng.randint(0, 0xFFFF)])
        ref = mavlink._x25crc_slow()
        ref.crc = init
        ref.accumulate(data)
        # WHEN checksummed, continued from `init` THEN it is pymavlink's x25crc
        assert crc(data, init) == ref.crc


# ---------------------------------------------------------------- encoding

@pytest.mark.parametrize("mid", IDS, ids=NAMES)
def test_encoded_bytes_equal_pymavlink_send_through_the_sequence_wrap(mid):
    # GIVEN an Encoder and a pymavlink MAVLink with the same system/component ids
    cls, method = MESSAGES[mid]
    out = io.BytesIO()
    mav = mavlink.MAVLink(out, srcSystem=42, srcComponent=200)
    enc = Encoder(42, 200)
    encode = getattr(enc, method)
    values_list = cases(mid)
    assert len(values_list) > 256   # the run goes past the sequence's wrap
    for k, values in enumerate(values_list):
        # WHEN each sends the same message
        ours = encode(*values)
        start = out.tell()
        mav.send(cls(*values))
        # THEN the bytes are the same, sequence number included (k mod 256)
        assert ours == out.getvalue()[start:], (k, values)
        assert ours[4] == k % 256


@pytest.mark.parametrize("mid", IDS, ids=NAMES)
def test_payload_is_cut_after_its_last_nonzero_byte_but_keeps_one(mid):
    # GIVEN all-zero fields, WHEN encoded THEN the payload is one zero byte
    # (MAVLink 2 truncation never removes the first byte), length field 1
    cls, method = MESSAGES[mid]
    packet = getattr(Encoder(1, 1), method)(*random_fields(cls, random.Random(0), 1.0))
    assert packet[1] == 1 and packet[10:-2] == b"\0" and len(packet) == 13
    # GIVEN the last field on the wire not zero THEN nothing is cut
    values = random_fields(cls, random.Random(0), 1.0)
    last = cls.fieldnames.index(cls.ordered_fieldnames[-1])
    values[last] = _INT_RANGES[cls.fieldtypes[last]][1]
    packet = getattr(Encoder(1, 1), method)(*values)
    assert packet[1] == cls.unpacker.size and len(packet) == 12 + cls.unpacker.size


def test_fewer_than_16_controls_are_sent_as_16_with_zeros():
    # GIVEN 4 rotor commands (what the autopilot has)
    cmd = [0.25, 0.5, 0.75, 1.0]
    # WHEN encoded THEN it is pymavlink's message with 12 explicit zeros
    ours = Encoder(1, 1).hil_actuator_controls(4000, cmd, 128, 0)
    assert ours == pymavlink_packet(mavlink.MAVLink_hil_actuator_controls_message,
                                    [4000, cmd + [0.0] * 12, 128, 0])


def test_a_value_out_of_range_raises_like_pymavlink_and_uses_no_sequence_number():
    # GIVEN an Encoder that has sent one message
    enc = Encoder(1, 1)
    enc.heartbeat(2, 12, 0, 0, 4)
    # WHEN a field is out of its type's range THEN struct.error, as pymavlink raises
    with pytest.raises(struct.error):
        enc.hil_gps(0, 3, 2**31, 0, 0, 0, 0, 0, 0, 0, 0, 0, 10)
    with pytest.raises(struct.error):
        mavlink.MAVLink_hil_gps_message(0, 3, 2**31, 0, 0, 0, 0, 0, 0, 0, 0, 0, 10).pack(
            mavlink.MAVLink(None))
    # THEN the next packet takes the next sequence number
    assert enc.heartbeat(2, 12, 0, 0, 4)[4] == 1
    with pytest.raises(ValueError):
        Encoder(256, 1)


# ---------------------------------------------------------------- decoding

@pytest.mark.parametrize("mid", IDS, ids=NAMES)
def test_decoding_pymavlinks_bytes_gives_pymavlinks_fields(mid):
    # GIVEN packets pymavlink packed from random values (payloads cut to every length)
    cls = MESSAGES[mid][0]
    dec, ref = Decoder(), mavlink.MAVLink(None)
    lengths = set()
    for values in cases(mid):
        packet = pymavlink_packet(cls, values, seq=17, sysid=3, compid=4)
        lengths.add(packet[1])
        # WHEN decoded THEN the id and every field equal pymavlink's decode (floats as
        # float32 bit patterns)
        got = dec.decode(packet)
        assert got is not None and got[0] == mid
        assert_same_fields(got[1], ref.decode(bytearray(packet)), cls)
    assert len(lengths) > 3 and dec.refused == 0


@pytest.mark.parametrize("mid", [HIL_SENSOR, HIL_GPS, BATTERY_STATUS], ids=NAMES[:3])
def test_a_payload_longer_than_known_is_cut_to_the_known_fields(mid):
    # GIVEN a packet from a newer dialect: 7 more extension bytes after the known fields
    cls = MESSAGES[mid][0]
    values = random_fields(cls, random.Random(11), 0.0)
    full = cls.unpacker.pack(*[v for f in _wire_values(cls, values) for v in f])
    longer = reframe(pymavlink_packet(cls, values), payload=full + b"\x01" * 7)
    # WHEN decoded THEN the known fields are there, as pymavlink reads them
    got = Decoder().decode(longer)
    assert got is not None
    assert_same_fields(got[1], mavlink.MAVLink(None).decode(bytearray(longer)), cls)


def _wire_values(cls, values):
    by_name = dict(zip(cls.fieldnames, values))
    return [by_name[n] if isinstance(by_name[n], list) else [by_name[n]]
            for n in cls.ordered_fieldnames]


def test_a_bundle_parses_in_order():
    # GIVEN one datagram as the simulator sends a frame: GPS, battery, sensor, truth
    enc = Encoder(1, 51)
    rng = random.Random(5)
    order = [HIL_GPS, BATTERY_STATUS, HIL_SENSOR, HIL_STATE_QUATERNION, HIL_SENSOR]
    values = [random_fields(MESSAGES[m][0], rng, 0.2) for m in order]
    datagram = b"".join(getattr(enc, MESSAGES[m][1])(*v) for m, v in zip(order, values))
    # WHEN parsed
    dec = Decoder()
    got = dec.parse(datagram)
    # THEN every message comes out, in order, with its fields
    assert [mid for mid, _ in got] == order
    ref = mavlink.MAVLink(None)
    ref_msgs = ref.parse_buffer(datagram)
    for (mid, fields), theirs in zip(got, ref_msgs):
        assert_same_fields(fields, theirs, MESSAGES[mid][0])
    assert [m.get_seq() for m in ref_msgs] == [0, 1, 2, 3, 4]
    assert dec.refused == 0
    # THEN a bytearray (what pymavlink users hold) parses the same
    assert repr(dec.parse(bytearray(datagram))) == repr(got)   # repr: NaN == NaN


def test_a_bad_packet_inside_a_bundle_costs_only_itself():
    # GIVEN GPS, sensor, GPS in one datagram, the sensor's payload corrupted
    enc = Encoder(1, 51)
    gps = random_fields(mavlink.MAVLink_hil_gps_message, random.Random(6), 0.0)
    sensor = bytearray(enc.hil_sensor(*random_fields(mavlink.MAVLink_hil_sensor_message,
                                                     random.Random(6), 0.0)))
    sensor[20] ^= 0x10
    datagram = enc.hil_gps(*gps) + bytes(sensor) + enc.hil_gps(*gps)
    # WHEN parsed THEN both GPS messages come out and the sensor is counted bad
    dec = Decoder()
    assert [mid for mid, _ in dec.parse(datagram)] == [HIL_GPS, HIL_GPS]
    assert dec.bad_crc == 1 and dec.refused == 1


def test_messages_not_accepted_are_skipped_unchecked_and_counted():
    # GIVEN a decoder for the autopilot's inputs only, and a frame that ends in truth
    dec = Decoder(accept=[HIL_GPS, HIL_SENSOR])
    enc = Encoder(1, 51)
    sensor = random_fields(mavlink.MAVLink_hil_sensor_message, random.Random(1), 0.0)
    truth = random_fields(mavlink.MAVLink_hil_state_quaternion_message, random.Random(1), 0.0)
    datagram = enc.hil_sensor(*sensor) + enc.hil_state_quaternion(*truth)
    # WHEN parsed THEN HIL_SENSOR is decoded and the truth passes as (id, None)
    (m1, f1), (m2, f2) = dec.parse(datagram)
    assert (m1, m2, f2) == (HIL_SENSOR, HIL_STATE_QUATERNION, None) and f1 is not None
    assert dec.skipped == 1 and dec.refused == 0
    with pytest.raises(ValueError):
        Decoder(accept=[999])


# ---------------------------------------------------------------- refusals

def _sensor_packet() -> bytes:
    values = random_fields(mavlink.MAVLink_hil_sensor_message, random.Random(2), 0.0)
    return pymavlink_packet(mavlink.MAVLink_hil_sensor_message, values)


def test_every_corrupted_byte_is_refused_never_decoded_never_raised():
    # GIVEN a good HIL_SENSOR packet
    packet = _sensor_packet()
    rng = random.Random(9)
    for pos in range(len(packet)):
        for flip in (0x01, 0x80, rng.randint(1, 255)):
            bad = bytearray(packet)
            bad[pos] ^= flip
            dec = Decoder()
            # WHEN one byte is changed THEN no fields come out and nothing raises:
            # CRC-16 catches every error within 16 bits; a changed id to a message the
            # codec does not know passes as (id, None), unchecked
            got = dec.parse(bytes(bad))
            assert all(fields is None for _, fields in got), (pos, flip)
            assert dec.refused + dec.skipped >= 1, (pos, flip)
            one = dec.decode(bytes(bad))
            assert one is None or one[1] is None, (pos, flip)


def test_a_truncated_packet_is_refused():
    # GIVEN every proper prefix of a packet (and the same after a good packet)
    packet = _sensor_packet()
    for n in range(len(packet)):
        dec = Decoder()
        # WHEN parsed THEN nothing comes out and one tail is counted malformed
        assert dec.parse(packet[:n]) == [] and dec.malformed == (1 if n else 0)
        assert dec.decode(packet[:n]) is None
        got = dec.parse(packet + packet[:n])
        assert [mid for mid, _ in got] == [HIL_SENSOR]


def test_a_wrong_crc_extra_is_refused():
    # GIVEN the same packet checksummed with each of the 255 other crc_extra values
    packet = _sensor_packet()
    dec = Decoder()
    for extra in range(256):
        if extra == mavlink.MAVLink_hil_sensor_message.crc_extra:
            continue
        # WHEN parsed THEN it is refused as a bad checksum
        assert dec.parse(reframe(packet, crc_extra=extra)) == []
    assert dec.bad_crc == 255
    # THEN (control) the right crc_extra through the same reframing decodes
    assert dec.decode(reframe(packet)) is not None


def test_a_signed_packet_is_refused_and_the_next_one_read():
    # GIVEN a packet pymavlink signed, then an unsigned one in the same datagram
    values = random_fields(mavlink.MAVLink_hil_sensor_message, random.Random(4), 0.0)
    signed = pymavlink_packet(mavlink.MAVLink_hil_sensor_message, values, signed=True)
    assert signed[2] == 1 and len(signed) == 12 + signed[1] + 13
    plain = _sensor_packet()
    # WHEN parsed THEN the signed one is counted and skipped, the next one decoded
    dec = Decoder()
    assert [mid for mid, _ in dec.parse(signed + plain)] == [HIL_SENSOR]
    assert dec.signed == 1 and dec.decode(signed) is None and dec.signed == 2


def test_an_unknown_incompat_flag_is_refused():
    # GIVEN a packet with incompat flag 0x02 (not defined: the spec says drop it), CRC right
    dec = Decoder()
    # WHEN parsed THEN it is refused
    assert dec.parse(reframe(_sensor_packet(), flags=0x02)) == []
    assert dec.unknown_flags == 1


def test_mavlink1_and_junk_are_refused_without_raising():
    # GIVEN a MAVLink 1 packet and random junk, some of it starting with 0xFD
    v1 = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(
        mavlink.MAVLink(None), force_mavlink1=True)
    rng = random.Random(12)
    junk = [v1] + [rng.randbytes(rng.randint(1, 120)) for _ in range(500)]
    junk += [b"\xfd" + rng.randbytes(rng.randint(0, 120)) for _ in range(500)]
    dec = Decoder()
    for data in junk:
        # WHEN parsed THEN no fields come out (a junk CRC passing 1 in 65536 aside:
        # the seed is fixed) and nothing raises
        assert all(fields is None for _, fields in dec.parse(data))
    assert dec.refused + dec.skipped >= len(junk)


# ---------------------------------------------------------------- a byte stream

def _stream_of_frames(count: int = 30) -> tuple[bytes, list[int]]:
    """`count` simulator frames as a serial line carries them (GPS and battery in one
    in five, then HIL_SENSOR), concatenated; and the message ids in order."""
    enc = Encoder(1, 51)
    rng = random.Random(21)
    data, ids = b"", []
    for k in range(count):
        frame = [HIL_GPS, BATTERY_STATUS, HIL_SENSOR] if k % 5 == 0 else [HIL_SENSOR]
        for mid in frame:
            data += getattr(enc, MESSAGES[mid][1])(*random_fields(MESSAGES[mid][0], rng, 0.3))
            ids.append(mid)
    return data, ids


def _feed(dec: StreamDecoder, data: bytes, sizes) -> list:
    """`data` fed in chunks of the given sizes (cycled), all the packets that came out."""
    out, offset = [], 0
    for n in sizes:
        if offset >= len(data):
            break
        out += dec.feed(data[offset:offset + n])
        offset += n
    while offset < len(data):
        out += dec.feed(data[offset:offset + sizes[-1]])
        offset += sizes[-1]
    return out


@pytest.mark.parametrize("chunking", ["bytes", "random", "whole"])
def test_a_stream_cut_anywhere_gives_the_datagrams_packets(chunking):
    # GIVEN frames as one stream, and the same bytes parsed as one datagram
    data, ids = _stream_of_frames()
    whole = Decoder().parse(data)
    rng = random.Random(3)
    sizes = {"bytes": [1], "random": [rng.randint(1, 200) for _ in range(400)],
             "whole": [len(data)]}[chunking]
    # WHEN the stream comes in chunks cut anywhere (a packet split over reads, several
    # in one read)
    dec = StreamDecoder()
    got = _feed(dec, data, sizes)
    # THEN every packet comes out once, in order, with the datagram's fields; nothing is
    # refused and nothing is left over
    assert [mid for mid, _ in got] == ids
    assert repr(got) == repr(whole)                  # repr: NaN == NaN
    assert dec.refused == 0 and dec.pending_bytes == 0


def test_a_partial_packet_waits_for_its_last_byte():
    # GIVEN one HIL_SENSOR packet, all but its last byte fed
    packet = _sensor_packet()
    dec = StreamDecoder()
    # WHEN fed THEN nothing comes out and the bytes are kept, not counted as malformed
    assert dec.feed(packet[:-1]) == [] and dec.pending_bytes == len(packet) - 1
    assert dec.malformed == 0
    # WHEN the last byte comes THEN the packet does
    assert [mid for mid, _ in dec.feed(packet[-1:])] == [HIL_SENSOR]
    assert dec.pending_bytes == 0


def test_noise_on_the_line_is_skipped_to_the_next_packet_and_counted_once():
    # GIVEN noise (no 0xFD in it) before, between and after packets: a port opened in
    # the middle of a packet, a glitch on the line
    packet = _sensor_packet()
    rng = random.Random(8)
    noise = [bytes(b for b in rng.randbytes(n) if b != 0xFD) for n in (40, 7, 300)]
    stream = noise[0] + packet + packet + noise[1] + packet + noise[2]
    for sizes in ([1], [13], [len(stream)]):
        dec = StreamDecoder()
        # WHEN fed, in any chunks
        got = _feed(dec, stream, sizes)
        # THEN the three packets come out and each run of noise is counted once
        assert [mid for mid, _ in got] == [HIL_SENSOR] * 3, sizes
        assert dec.malformed == 3 and dec.bad_crc == 0, sizes
        assert dec.pending_bytes == 0


def test_a_corrupted_packet_costs_at_most_the_next_one():
    # GIVEN ten packets, one of them with a byte changed (each byte in turn: its
    # length, its flags, its payload, its checksum)
    packet = _sensor_packet()
    for pos in range(1, len(packet)):
        bad = bytearray(packet)
        bad[pos] ^= 0x40
        stream = packet * 4 + bytes(bad) + packet * 5
        dec = StreamDecoder()
        # WHEN fed in 16-byte chunks
        got = _feed(dec, stream, [16])
        # THEN nothing raises, the corrupted packet never decodes, and the framing is
        # found again: a wrong length skips at most into the next packet (the MAVLink C
        # parser's way: a refused packet is skipped by its length)
        decoded = [mid for mid, fields in got if fields is not None]
        assert decoded == [HIL_SENSOR] * len(decoded)
        assert 8 <= len(decoded) <= 9, (pos, len(decoded))
        assert dec.refused + dec.skipped >= 1, pos
        # AND the next packets after it all decode (no lasting loss of framing)
        assert [mid for mid, _ in dec.feed(packet * 3)][-3:] == [HIL_SENSOR] * 3, pos


def test_a_signed_packet_in_a_stream_is_refused_and_skipped_with_its_signature():
    values = random_fields(mavlink.MAVLink_hil_sensor_message, random.Random(4), 0.0)
    signed = pymavlink_packet(mavlink.MAVLink_hil_sensor_message, values, signed=True)
    plain = _sensor_packet()
    dec = StreamDecoder()
    # WHEN a signed packet and an unsigned one come split over reads
    stream = signed + plain
    got = dec.feed(stream[:30]) + dec.feed(stream[30:])
    # THEN the signed one is counted and the next one decoded
    assert [mid for mid, _ in got] == [HIL_SENSOR] and dec.signed == 1
