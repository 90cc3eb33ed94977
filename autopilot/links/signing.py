# signing.py - MAVLink 2 signing on the ground-station links: the key, its file, the rules
"""The signing key of the ground-station links, where it is kept, and what may come unsigned.

Signing itself is pymavlink's (``MAVLink.signing``: ``_pack`` signs, ``decode`` checks
with ``check_signature`` and ``allow_unsigned_callback``); ``links/gcs_link.py`` turns it
on for its encoder and links. The rules, from the MAVLink spec (mavlink.io, "Message
Signing", mavlink-devguide en/guide/message_signing.md):

- The key is 32 bytes. Its file holds one line: 64 hex digits (the key itself), or a
  passphrase whose key is the SHA-256 of its UTF-8 bytes ("a user-entered string ...
  run through SHA-256", the spec's Secret Key Management; MAVProxy's ``signing setup`` /
  ``signing key PASSPHRASE`` derive it so in mavproxy_signing.py ``passphrase_to_key``,
  from the passphrase's ASCII bytes: the same bytes for an ASCII passphrase). A line of
  exactly 64 hex digits is always read as a key.
- The key is never exposed (spec: "must not be exposed in MAVLink parameters ... log
  files"): nothing here prints it, errors name the file only.
- A key file that the group or others may read or write is refused, as ssh refuses a
  private key file (``chmod 600 FILE``); one this process writes is 0600 from its
  creation (``os.open`` with the mode, never a chmod after) and replaces the old one
  atomically (write, fsync, rename, fsync the folder).
- Timestamps are 10 us units since 2015-01-01 GMT (unix 1420070400). This process has
  a real-time clock, so it starts from it ("the maximum of the timestamp implied by the
  system clock and the stored timestamp": nothing is stored, the clock is the store).
- Unsigned messages accepted: RADIO_STATUS only, the spec's example ("RADIO_STATUS
  packets are always accepted without signing (to make life easier for telemetry
  radios)"), and in PX4's list (src/modules/mavlink/mavlink_sign_control.cpp
  ``unsigned_messages``: RADIO_STATUS, ADSB_VEHICLE, COLLISION; the other two are not
  read by this autopilot, so they stay refused). "All other packets will be rejected if
  not signed!"
"""
from __future__ import annotations

import hashlib
import os
import re
import stat
import time
from pathlib import Path

__all__ = ["KEY_FILE_NAME", "KEY_BYTES", "ALLOWED_UNSIGNED", "MAX_TIMESTAMP", "SigningKeyError",
           "key_from_passphrase", "key_from_line", "load_key", "save_key", "remove_key",
           "timestamp_now", "allow_unsigned", "is_disable_request"]

#: The key file's default name, beside the parameter file (``python -m autopilot``).
KEY_FILE_NAME = "signing.key"
KEY_BYTES = 32
#: The signing epoch, 2015-01-01 00:00 GMT, as a unix time [s] (the spec's offset).
SIGNING_EPOCH_UNIX_S = 1420070400
#: MAVLINK_MSG_ID_RADIO_STATUS (common.xml 109), the one message taken unsigned. The id
#: is written out so that the key can be read before pymavlink is imported (the start
#: refuses a bad key file at once).
RADIO_STATUS_ID = 109
ALLOWED_UNSIGNED = frozenset((RADIO_STATUS_ID,))
#: The largest starting timestamp taken (SETUP_SIGNING's initial_timestamp): the field
#: on the wire has 48 bits, and each packet sent adds one, so leave room for 2^32 of
#: them (pymavlink packs the counter as 64 bits and keeps the low 48: past 2^48 the
#: timestamps sent would wrap to 0, and past 2^64 packing raises).
MAX_TIMESTAMP = 2 ** 48 - 2 ** 32

_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


class SigningKeyError(ValueError):
    """A key file that cannot be used; the message names the file, never the key."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The key of a passphrase: SHA-256 of its UTF-8 bytes."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_from_line(line: str) -> bytes:
    """The key a key file's line gives: 64 hex digits as they are, else a passphrase.
    Surrounding white space is not part of it (MAVProxy's passphrase is one word)."""
    text = line.strip()
    if not text:
        raise ValueError("no key or passphrase")
    if _HEX_KEY.fullmatch(text):
        return bytes.fromhex(text)
    return key_from_passphrase(text)


def load_key(path: Path) -> bytes:
    """The key in `path`; SigningKeyError if the file is missing, unreadable, open to
    the group or others, or not one line holding a key or passphrase."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as e:
        raise SigningKeyError(f"cannot read the signing key file {path}: "
                              f"{e.strerror or e}") from None
    try:
        st = os.fstat(fd)   # the file opened, not a name that may have changed since
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"the signing key file {path} is not a regular file")
        if st.st_mode & 0o077:
            raise SigningKeyError(
                f"the signing key file {path} is open to others (mode "
                f"{stat.S_IMODE(st.st_mode):04o}): run chmod 600 {path}")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(4096 + 1)
    finally:
        os.close(fd)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise SigningKeyError(f"the signing key file {path} is not UTF-8 text") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(data) > 4096 or len(lines) != 1:
        raise SigningKeyError(f"the signing key file {path} must hold one line: 64 hex "
                              "digits or a passphrase")
    return key_from_line(lines[0])


def save_key(path: Path, key: bytes) -> None:
    """Write `key` to `path` as 64 hex digits, mode 0600, replacing any old file
    atomically (a crash leaves the old key or the new one, never half a file)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)     # left by a crash of a process with this PID
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        try:
            os.write(fd, (key.hex() + "\n").encode("ascii"))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def remove_key(path: Path) -> bool:
    """Remove the key file (signing disabled); True if there was one."""
    path = Path(path)
    try:
        path.unlink()
    except FileNotFoundError:
        return False
    _fsync_folder(path.parent)
    return True


def _fsync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def timestamp_now(unix_s: float | None = None) -> int:
    """The signing timestamp of the wall clock now (or of `unix_s`) [10 us since 2015]."""
    now = time.time() if unix_s is None else unix_s
    return int((max(now, SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 100_000)


def allow_unsigned(mav, msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback``: may this message come unsigned (or with
    a signature that does not check)?"""
    return msg_id in ALLOWED_UNSIGNED


def is_disable_request(key: bytes, initial_timestamp: int) -> bool:
    """SETUP_SIGNING with an all-zero key and timestamp 0 disables signing (common.xml)."""
    return initial_timestamp == 0 and not any(key)
