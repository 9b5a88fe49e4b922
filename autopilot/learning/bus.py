"""The zenoh bus of the learning loop: session config, key expressions, safe payloads.

Facts this follows (measured with eclipse-zenoh 1.10.2, DESIGN section 5):
peer mode with multicast scouting off (otherwise two test runs hear each
other), ``scouting/delay`` 0 (opens in ms instead of ~0.5 s), explicit
listen/connect endpoints, and the bound locator read back from the admin
space so ``tcp/127.0.0.1:0`` needs no port guessing. A session must be
closed (``with`` block): one left open at exit hangs the interpreter.

Payloads are bundles (:mod:`autopilot.learning.bundle`): JSON plus raw
arrays, never pickles, so nothing received can run code.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from morph_core.errors import MorphError

from .bundle import pack_bundle, unpack_bundle

MAX_MESSAGE_BYTES = 64 << 20


class ZenohError(MorphError):
    """A zenoh session could not be opened; the message is zenoh's, without its Rust source locations."""


def zenoh_config(listen: tuple[str, ...] = ("tcp/127.0.0.1:0",), connect: tuple[str, ...] = (),
                 mode: str = "peer") -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("adminspace/enabled", "true")
    # Payloads over 3 KB would otherwise go through /dev/shm files that a killed process leaves behind.
    c.insert_json5("transport/shared_memory/enabled", "false")
    # The transport drops any message larger than this (zenoh's default is 1 GiB): bounds what a peer can
    # make us hold in memory; the autopilot refuses model updates far smaller (model_link.MODEL_MAX_BYTES).
    c.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    return c


_RUST_LOCATION = re.compile(r" at /\S+?\.rs:\d+\.?")
_OS_ERROR = re.compile(r"([A-Za-z][^:\[\]]*?) \(os error \d+\)")
_JSON5_MESSAGE = re.compile(r'msg: "(.*?)"', re.S)


def describe_zenoh_error(exc: Exception) -> str:
    """Zenoh's error text made readable: the innermost OS reason where there is one."""
    text = _RUST_LOCATION.sub("", str(exc))
    os_error = _OS_ERROR.search(text)
    if os_error:
        return os_error.group(1)[0].lower() + os_error.group(1)[1:]
    json5 = _JSON5_MESSAGE.search(text)
    if json5:
        text = json5.group(1)
    return text.strip().rstrip(".")


def open_session(listen: tuple[str, ...] = ("tcp/127.0.0.1:0",), connect: tuple[str, ...] = (),
                 mode: str = "peer") -> zenoh.Session:
    """``zenoh.open`` of :func:`zenoh_config`, raising :class:`ZenohError` with a message a user can act on."""
    try:
        return zenoh.open(zenoh_config(listen=listen, connect=connect, mode=mode))
    except zenoh.ZError as exc:
        reason = describe_zenoh_error(exc)
        if "address already in use" in reason.lower():
            reason += " (another autopilot, learner or router listens there; choose another port, 0 = a free one)"
        where = "; ".join(f"{verb} {' '.join(eps)}" for verb, eps in (("listen on", listen), ("join", connect))
                          if eps)
        raise ZenohError(f"cannot open zenoh ({where}): {reason}") from None


def listening_locators(session: zenoh.Session, timeout_s: float = 1.0) -> list[str]:
    """The endpoints this session really listens on (port 0 resolved), from the admin space."""
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            doc = json.loads(reply.ok.payload.to_string())
        except (ValueError, UnicodeDecodeError):
            continue
        if isinstance(doc, dict) and doc.get("locators"):
            return list(doc["locators"])
    return []


@dataclass(frozen=True)
class Keys:
    """Key expressions of one vehicle, all under ``morph/<sysid>/``."""

    sysid: int

    @property
    def root(self) -> str:
        return f"morph/{self.sysid}"

    @property
    def flight_data(self) -> str:
        return f"{self.root}/flight_data"

    @property
    def model_update(self) -> str:
        return f"{self.root}/model/update"

    @property
    def model_status(self) -> str:
        return f"{self.root}/model/status"

    @property
    def model_current(self) -> str:
        return f"{self.root}/model/current"

    @property
    def learner_status(self) -> str:
        return f"{self.root}/learner/status"

    @property
    def learner_retrain(self) -> str:
        return f"{self.root}/learner/retrain"

    def alive(self, role: str) -> str:
        """Liveliness token of a process: gone within ms of a crash, but not of a hang."""
        return f"{self.root}/alive/{role}"

    def heartbeat(self, role: str) -> str:
        """Application heartbeat (JSON, 1 Hz): what tells a hung process from a live one."""
        return f"{self.root}/heartbeat/{role}"


def wait_matching(entity, timeout_s: float) -> bool:
    """Wait until a publisher/querier has a match: a put or get before that is lost."""
    deadline = time.monotonic() + timeout_s
    while not entity.matching_status.matching:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def undeclare_all(*entities) -> None:
    """Undeclare zenoh entities, tolerating ones whose session is already closed."""
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:
            pass


HEARTBEAT_PERIOD_S = 1.0
HEARTBEAT_LOST_S = 3.5


class Presence:
    """This process on the bus: a liveliness token plus a 1 Hz heartbeat (call ``tick``)."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str):
        self.role = role
        self._token = session.liveliness().declare_token(keys.alive(role))
        self._pub = session.declare_publisher(keys.heartbeat(role))
        self._next = 0.0
        self._count = 0

    def tick(self, now: float, info: dict | None = None) -> None:
        if now < self._next:
            return
        self._next = now + HEARTBEAT_PERIOD_S
        self._count += 1
        self._pub.put(json.dumps({"role": self.role, "count": self._count, **(info or {})}))

    def close(self) -> None:
        undeclare_all(self._pub, self._token)


class PeerWatch:
    """Whether another process is there: its liveliness token and its heartbeat's age.

    Zenoh calls back on its own threads; the callbacks only store times and flags.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, clock=time.monotonic):
        self.role = role
        self._clock = clock
        self.token = False
        self.token_since: float | None = None
        self.last_beat: float | None = None
        self._sub_token = session.liveliness().declare_subscriber(keys.alive(role), self._on_token, history=True)
        self._sub_beat = session.declare_subscriber(keys.heartbeat(role), self._on_beat)

    def _on_token(self, sample) -> None:
        self.token = sample.kind == zenoh.SampleKind.PUT
        self.token_since = self._clock() if self.token else None

    def _on_beat(self, _sample) -> None:
        self.last_beat = self._clock()

    def state(self, now: float | None = None) -> str:
        """"absent" (no token), "hung" (token but no heartbeat for HEARTBEAT_LOST_S) or "alive"."""
        now = self._clock() if now is None else now
        if not self.token:
            return "absent"
        heard = max(t for t in (self.last_beat, self.token_since) if t is not None)
        if now - heard > HEARTBEAT_LOST_S:
            return "hung"
        return "alive"

    def close(self) -> None:
        undeclare_all(self._sub_token, self._sub_beat)


def pack_flight_batch(columns: dict[str, np.ndarray], meta: dict) -> bytes:
    """A batch of flight samples (equal-length float columns) as bundle bytes."""
    n = {len(v) for v in columns.values()}
    if len(n) != 1:
        raise ValueError("flight batch columns must have one length")
    return pack_bundle({"kind": "flight_batch", **meta}, {k: np.asarray(v, dtype=np.float64) for k, v in columns.items()})


def unpack_flight_batch(blob: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    meta, arrays, _ = unpack_bundle(blob)
    if meta.get("kind") != "flight_batch":
        raise ValueError(f"not a flight batch: kind {meta.get('kind')!r}")
    return meta, arrays
