"""MAVLink 2 message signing on the vehicle's GCS links, as the MAVLink signing spec lays it out.

This module is the vehicle's side (its key and stream table, persistence, SETUP_SIGNING); the codec both
ends share (keys, key files, timestamps, the signature of a frame) is :mod:`morph_core.signing`.

- **Key.** One 32-byte secret for every GCS link, kept with the signing
  timestamp in the state directory (``signing.json``, mode 0600, replaced
  atomically). It is set from the command line (``--signing-key``) or by
  SETUP_SIGNING, which is taken only from a link the operator opened as secure
  (``--secure-gcs``, loopback only); from any other link it is refused and
  answered with a STATUSTEXT. An all-zero key with timestamp 0 turns signing
  off (the spec's way). The key is never logged, sent or shown: only its id,
  the first 8 hex digits of its SHA-256.
- **Out.** With a key every frame is signed: link id = the link's index, one
  timestamp for all links in 10 us ticks since 2015-01-01, never behind the
  wall clock, one more for every frame.
- **In.** Frames are parsed without a key and checked here, because
  pymavlink's own check records a stream's timestamp before it verifies the
  signature (one forged frame with a far-future timestamp would lock the real
  ground station out) and reports every refusal alike. A frame is admitted
  when it is signed with the key and newer than the last one of its stream
  (link id, system, component; one table for all links, so a frame captured on
  one link and replayed on another is still old); a stream not seen before must
  be at most one minute behind the vehicle's timestamp and newer than anything
  accepted before the last restart. Unsigned frames are refused except
  RADIO_STATUS (the spec's suggested list: radios do not hold the key); on a
  secure link everything is admitted. Each refused kind (``unsigned``,
  ``bad signature``, ``replayed``) is counted and reported once.
- **Logs.** A telemetry log gets frames with the signature removed and never
  a SETUP_SIGNING (the spec's logging rule).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from pathlib import Path

from morph_core.atomic import write_atomic
from morph_core.signing import (
    KEY_BYTES,
    MAX_TIMESTAMP,
    SECRET_FILE_MODE,
    SigningError,
    clock_ticks,
    is_signed_v2,
    key_id,
    signature_fields,
    signature_ok,
)

log = logging.getLogger("autopilot.signing")

NEW_STREAM_WINDOW_TICKS = 6_000_000  # a new stream may be at most one minute behind
ALLOWED_UNSIGNED = frozenset({"RADIO_STATUS"})
SIGNING_FILE = "signing.json"
STATE_FORMAT = 1
PERSIST_PERIOD_S = 10.0  # the spec asks for at least once a minute
MAX_STREAMS = 256  # streams remembered; the least recently heard is forgotten first
REFUSALS = ("unsigned", "bad signature", "replayed")
_MAV_SEVERITY_WARNING, _MAV_SEVERITY_NOTICE = 4, 5


# --- the vehicle's signing state ----------------------------------------------------


def _whole(value) -> int:
    if type(value) is not int:
        raise ValueError(f"{value!r} is not a whole number")
    return value


class Signing:
    """Key, timestamp and stream table of the vehicle, shared by all its GCS links.

    ``prepare``/``packed`` wrap every frame a link packs; ``admit`` decides on every
    frame that comes in. ``on_refused(kind, text)`` is told of every refusal (the
    vehicle loop counts them and reports each kind once); ``notify(severity, text)``
    of key changes.
    """

    def __init__(self, path: Path | None = None, writer=None, clock: Callable[[], float] = time.time):
        self.path = path
        self.writer = writer  # a BackgroundWriter; None: write in place
        self._clock = clock
        self.key: bytes | None = None
        self.timestamp = clock_ticks(clock())
        self.floor = 0  # newest timestamp accepted before the last restart
        self.accepted_max = 0  # newest timestamp accepted
        self.streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self.counts: Counter[str] = Counter()
        self.disabled_on_purpose = False
        self.on_refused: Callable[[str, str], None] = lambda kind, text: None
        self.notify: Callable[[int, str], None] = lambda severity, text: None
        self._dirty = False
        self._next_persist = 0.0

    # --- persistence -------------------------------------------------------------
    @classmethod
    def load(cls, path: Path, writer=None, clock: Callable[[], float] = time.time) -> Signing:
        """The state in ``path`` (no file: signing off). A file that does not read is an error:
        running unsigned because a key file was damaged would be a silent downgrade."""
        s = cls(path, writer, clock)
        if not path.exists():
            return s
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
                raise ValueError("unknown format")
            key = None if doc.get("key") is None else bytes.fromhex(doc["key"])
            if key is not None and (len(key) != KEY_BYTES or key == bytes(KEY_BYTES)):
                raise ValueError("the key is not 32 bytes")
            stamps = [_whole(doc.get("timestamp", 0)), _whole(doc.get("accepted_max", 0))]
            streams = [tuple(_whole(v) for v in row) for row in doc.get("streams", [])]
            if any(not 0 <= t <= MAX_TIMESTAMP for t in stamps) or any(
                len(row) != 4 or not all(0 <= v <= 255 for v in row[:3]) or not 0 <= row[3] <= MAX_TIMESTAMP
                for row in streams
            ):
                raise ValueError("a timestamp or stream is out of range")
        except (OSError, ValueError, TypeError, AttributeError) as exc:
            raise SigningError(
                f"signing state {path} is unreadable ({exc}); remove it to start without a signing key"
            ) from None
        s.key = key
        s.timestamp = max(s.timestamp, stamps[0])
        s.floor = s.accepted_max = stamps[1]
        for link_id, system, component, ts in streams[-MAX_STREAMS:]:
            s.streams[(link_id, system, component)] = ts
        return s

    def state_json(self) -> bytes:
        doc = {
            "format": STATE_FORMAT,
            "key": self.key.hex() if self.key is not None else None,
            "timestamp": self.timestamp,
            "accepted_max": self.accepted_max,
            "streams": [[*stream, ts] for stream, ts in self.streams.items()],
        }
        return json.dumps(doc).encode()

    def persist(self) -> None:
        self._dirty = False
        if self.path is None:
            return
        if self.writer is not None:
            self.writer.submit(self.path, self.state_json(), mode=SECRET_FILE_MODE)
        else:
            write_atomic(self.path, self.state_json(), mode=SECRET_FILE_MODE)

    def flush(self) -> None:
        """Persist now if anything changed since the last write (at exit)."""
        if self._dirty:
            self.persist()

    def tick(self, now: float) -> None:
        """Housekeeping (monotonic ``now``): follow the wall clock, persist what changed now and then."""
        self.timestamp = max(self.timestamp, clock_ticks(self._clock()))
        if self._dirty and now >= self._next_persist:
            self._next_persist = now + PERSIST_PERIOD_S
            self.persist()

    # --- the key -------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self.key is not None and not self.disabled_on_purpose

    def set_key(self, key: bytes, initial_timestamp: int = 0) -> None:
        """A new key (all zero with timestamp 0: signing off). Streams start anew."""
        key = bytes(key)
        if len(key) != KEY_BYTES:
            raise SigningError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        if key == bytes(KEY_BYTES):
            self.remove_key()
            return
        if 0 <= initial_timestamp <= MAX_TIMESTAMP:
            self.timestamp = max(self.timestamp, int(initial_timestamp))
        changed = key != self.key
        self.key = key
        if changed:
            self.streams.clear()
        self.persist()
        log.info("signing key %s set", key_id(key))

    def remove_key(self) -> None:
        self.key = None
        self.streams.clear()
        self.persist()
        log.warning("signing key removed: frames are no longer signed or checked")

    # --- frames out ------------------------------------------------------------------
    def prepare(self, mav, link_id: int) -> None:
        """Set up ``mav`` to sign (or not) the frame it packs next."""
        s = mav.signing
        if not self.enabled:
            s.sign_outgoing, s.secret_key = False, None
            return
        s.secret_key, s.sign_outgoing, s.link_id = self.key, True, link_id
        s.timestamp = max(self.timestamp, clock_ticks(self._clock()))

    def packed(self, mav) -> None:
        """After packing: pymavlink advanced the codec's timestamp past the one it used."""
        if mav.signing.sign_outgoing:
            self.timestamp = max(self.timestamp, mav.signing.timestamp)

    # --- frames in -------------------------------------------------------------------
    def admit(self, msg, secure: bool = False) -> bool:
        """Whether a received message may be acted on (see the module docstring)."""
        if not self.enabled:
            return True
        if secure:
            self.counts["secure link"] += 1
            return True
        frame = msg.get_msgbuf()
        if not is_signed_v2(frame):
            if msg.get_type() in ALLOWED_UNSIGNED:
                self.counts["allowed unsigned"] += 1
                return True
            return self._refuse("unsigned", msg)
        assert self.key is not None  # enabled: a key is set
        if not signature_ok(self.key, frame):
            return self._refuse("bad signature", msg)
        link_id, ts = signature_fields(frame)
        stream = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return self._refuse("replayed", msg)
        elif ts <= self.floor or ts + NEW_STREAM_WINDOW_TICKS < self.timestamp:
            return self._refuse("replayed", msg)
        self.streams[stream] = ts
        self.streams.move_to_end(stream)
        while len(self.streams) > MAX_STREAMS:
            self.streams.popitem(last=False)
        self.accepted_max = max(self.accepted_max, ts)
        self.timestamp = max(self.timestamp, ts)
        self._dirty = True
        self.counts["signed"] += 1
        return True

    def _refuse(self, kind: str, msg) -> bool:
        self.counts[kind] += 1
        self.on_refused(kind, f"{kind} {msg.get_type()} refused")
        return False

    def stats(self) -> dict:
        return {
            "enabled": self.enabled,
            "key_id": key_id(self.key) if self.key is not None else None,
            "disabled_on_purpose": self.disabled_on_purpose,
            "streams": len(self.streams),
            "timestamp": self.timestamp,
            "counts": dict(self.counts),
        }


class SigningService:
    """SETUP_SIGNING: taken from a secure link only, as the spec allows.

    A refusal is answered on its link at most once per REFUSAL_REPLY_PERIOD_S, so a
    flood of SETUP_SIGNING cannot turn the vehicle into a STATUSTEXT source."""

    REFUSAL_REPLY_PERIOD_S = 1.0

    def __init__(self, signing: Signing, out, clock: Callable[[], float] = time.monotonic):
        self.signing = signing
        self.out = out
        self.clock = clock
        self.refused = 0
        self._next_reply: dict[int, float] = {}

    def handle(self, link, msg) -> bool:
        if msg.get_type() != "SETUP_SIGNING":
            return False
        if not getattr(link, "secure", False):
            self.refused += 1
            now = self.clock()
            if now >= self._next_reply.get(id(link), 0.0):
                self._next_reply[id(link)] = now + self.REFUSAL_REPLY_PERIOD_S
                self.out.statustext(_MAV_SEVERITY_WARNING, "SETUP_SIGNING refused: not a secure link", link)
            return True
        key = bytes(msg.secret_key)
        ts = int(msg.initial_timestamp)
        if key == bytes(KEY_BYTES):
            if ts != 0:
                self.out.statustext(_MAV_SEVERITY_WARNING, "SETUP_SIGNING refused: zero key needs timestamp 0", link)
                return True
            self.signing.remove_key()
            self.out.statustext(_MAV_SEVERITY_WARNING, "signing off (SETUP_SIGNING)")
            return True
        self.signing.set_key(key, ts if ts <= MAX_TIMESTAMP else 0)
        if self.signing.disabled_on_purpose:
            self.out.statustext(_MAV_SEVERITY_WARNING, f"key {key_id(key)} kept; signing off this run", link)
        else:
            self.out.statustext(_MAV_SEVERITY_NOTICE, f"signing on, key {key_id(key)}")
        return True
