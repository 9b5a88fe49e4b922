"""MAVLink 2 signing as both ends need it: keys, key files, timestamps, and the signature of a frame.

The vehicle's signing state (its stream table, persistence, SETUP_SIGNING) is the autopilot's
(:mod:`autopilot.gcs.signing`); a ground station signs and checks with these alone, so the client never
imports the autopilot. Everything follows the MAVLink signing spec: a 32-byte secret, a 48-bit timestamp in
10 us ticks since 2015-01-01, and the first 6 bytes of SHA-256(key + frame) as the signature.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as M

from .atomic import write_atomic
from .errors import MorphError

KEY_BYTES = 32
TICKS_PER_S = 100_000  # signing timestamps count 10 us
EPOCH_2015_UNIX_S = 1_420_070_400  # their zero, 2015-01-01 GMT
MAX_TIMESTAMP = (1 << 48) - 1  # 48 bits on the wire
SECRET_FILE_MODE = 0o600
_SIGNATURE_LEN = M.MAVLINK_SIGNATURE_BLOCK_LEN
_V2_HEADER_LEN = 10


class SigningError(MorphError):
    """A signing key or signing state file is unusable."""


def clock_ticks(unix_s: float | None = None) -> int:
    """The signing timestamp the wall clock implies (10 us ticks since 2015-01-01)."""
    t = time.time() if unix_s is None else unix_s
    return min(MAX_TIMESTAMP, max(0, int((t - EPOCH_2015_UNIX_S) * TICKS_PER_S)))


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def key_from_passphrase(passphrase: str) -> bytes:
    """SHA-256 of the passphrase: the key MAVProxy's ``signing setup PASSPHRASE`` makes of it."""
    if not passphrase:
        raise SigningError("an empty passphrase is no key")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_id(key: bytes) -> str:
    """What may be shown of a key: the first 8 hex digits of its SHA-256."""
    return hashlib.sha256(key).hexdigest()[:8]


def read_key_file(path: str | Path) -> bytes:
    """A key file: the 32-byte key as 64 hexadecimal digits (whitespace around them ignored)."""
    try:
        text = Path(path).read_text(encoding="ascii").strip()
    except OSError as exc:
        raise SigningError(f"cannot read signing key file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise SigningError(f"signing key file {path} is not 64 hexadecimal digits") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise SigningError(f"signing key file {path} must hold {KEY_BYTES} bytes as {2 * KEY_BYTES} hexadecimal digits")
    if key == bytes(KEY_BYTES):
        raise SigningError(f"signing key file {path} holds the all-zero key, which means 'no signing'")
    return key


def write_key_file(path: str | Path, key: bytes) -> None:
    """Write a key file (mode 0600, atomically)."""
    if len(key) != KEY_BYTES:
        raise SigningError(f"a signing key is {KEY_BYTES} bytes")
    write_atomic(path, (key.hex() + "\n").encode("ascii"), mode=SECRET_FILE_MODE)


# --- frames ---------------------------------------------------------------------


def is_signed_v2(frame) -> bool:
    return (
        len(frame) > _V2_HEADER_LEN + 2 + _SIGNATURE_LEN
        and frame[0] == M.PROTOCOL_MARKER_V2
        and bool(frame[2] & M.MAVLINK_IFLAG_SIGNED)
    )


def signature_fields(frame) -> tuple[int, int]:
    """(link id, timestamp) of a signed MAVLink 2 frame."""
    return frame[-13], int.from_bytes(bytes(frame[-12:-6]), "little")


def signature_ok(key: bytes, frame) -> bool:
    expected = hashlib.sha256(key + bytes(frame[:-6])).digest()[:6]
    return hmac.compare_digest(expected, bytes(frame[-6:]))


def loggable(frame: bytes) -> bytes | None:
    """The frame as a log may keep it: signature removed, and None for SETUP_SIGNING."""
    if not frame or frame[0] != M.PROTOCOL_MARKER_V2 or len(frame) < _V2_HEADER_LEN + 2:
        return bytes(frame)
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    if msg_id == M.MAVLINK_MSG_ID_SETUP_SIGNING:
        return None
    if not is_signed_v2(frame) or msg_id not in M.mavlink_map:
        return bytes(frame)
    body = bytearray(frame[: -(_SIGNATURE_LEN + 2)])
    body[2] &= ~M.MAVLINK_IFLAG_SIGNED & 0xFF
    crc = M.x25crc(body[1:])
    crc.accumulate(bytes([M.mavlink_map[msg_id].crc_extra]))
    return bytes(body) + crc.crc.to_bytes(2, "little")
