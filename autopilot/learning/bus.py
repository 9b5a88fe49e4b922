"""The zenoh bus of the learning loop: session config, key expressions, safe payloads.

Facts this follows (measured with eclipse-zenoh 1.10.2, DESIGN section 5):
peer mode with multicast scouting off (otherwise two test runs hear each
other), ``scouting/delay`` 0 (opens in ms instead of ~0.5 s), explicit
listen/connect endpoints, and the bound locator read back from the admin
space so ``tcp/127.0.0.1:0`` needs no port guessing. A session must be
closed (``with`` block): one left open at exit hangs the interpreter.

Payloads are bundles (:mod:`autopilot.learning.bundle`): JSON plus raw
arrays, never pickles, so nothing received can run code.

Authentication: with a shared key every write topic carries an HMAC-SHA256
and a revision (wall-clock nanoseconds, strictly increasing per sender):
bundles (flight data, model updates) in their header, JSON messages (model
verdicts, retrain requests) as ``revision`` and ``hmac`` fields beside the
rest (:func:`sign_json`). A receiver with the key refuses anything without a
valid HMAC and anything not newer than the newest it took on that topic
(:class:`Freshness`): a replay changes nothing. Without a key JSON messages
still carry a revision, unchecked.

A session config file (``--zenoh-config``: TLS, user and password, a router
to join; ``morph-gcs router --generate`` writes them) is read as it is; only
the settings this loop relies on are laid over it (scouting off, no shared
memory, the message size cap).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from morph_core.errors import MorphError

from .bundle import MAX_REVISION, next_revision, pack_bundle, read_bundle

MAX_MESSAGE_BYTES = 64 << 20


class ZenohError(MorphError):
    """A zenoh session could not be opened; the message is zenoh's, without its Rust source locations."""


class AuthError(MorphError):
    """A message on the bus is not signed with the key, or not newer than one already taken."""


class BusConfigError(MorphError):
    """A zenoh session config file is missing or malformed."""


def zenoh_config(
    listen: tuple[str, ...] | None = ("tcp/127.0.0.1:0",),
    connect: tuple[str, ...] | None = (),
    mode: str | None = "peer",
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A session config: ``config_file`` as it is (None: zenoh's defaults), then ``mode``,
    ``listen`` and ``connect`` unless None, then the settings the loop relies on."""
    if config_file is not None:
        try:
            c = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise BusConfigError(f"zenoh config {config_file}: {describe_zenoh_error(exc)}") from None
    else:
        c = zenoh.Config()
    if mode is not None:
        c.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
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
    """Zenoh's error text made readable, on one line: the innermost OS reason where there is one."""
    text = _RUST_LOCATION.sub("", str(exc))
    os_error = _OS_ERROR.search(text)
    if os_error:
        return os_error.group(1)[0].lower() + os_error.group(1)[1:]
    json5 = _JSON5_MESSAGE.search(text)
    if json5:
        text = json5.group(1)
    return " ".join(text.split()).rstrip(".")[:300]


def open_session(
    listen: tuple[str, ...] | None = ("tcp/127.0.0.1:0",),
    connect: tuple[str, ...] | None = (),
    mode: str | None = "peer",
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """``zenoh.open`` of :func:`zenoh_config`, raising :class:`ZenohError` (or :class:`BusConfigError`
    for a bad ``config_file``) with a message a user can act on."""
    try:
        return zenoh.open(zenoh_config(listen=listen, connect=connect, mode=mode, config_file=config_file))
    except zenoh.ZError as exc:
        reason = describe_zenoh_error(exc)
        if "address already in use" in reason.lower():
            reason += " (another autopilot, learner or router listens there; choose another port, 0 = a free one)"
        where = "; ".join(
            [
                *(f"{verb} {' '.join(eps)}" for verb, eps in (("listen on", listen), ("join", connect)) if eps),
                *([f"config {config_file}"] if config_file is not None else []),
            ]
        )
        raise ZenohError(f"cannot open zenoh{f' ({where})' if where else ''}: {reason}") from None


def endpoint_host(endpoint: str) -> str:
    """The host of a zenoh endpoint ``proto/host:port[?metadata][#config]``."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    host = address.rpartition(":")[0] or address
    return host.strip("[]")


def is_loopback_endpoint(endpoint: str) -> bool:
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_key_policy(listen, connect, config_file, key: bytes | None, allow_unsigned: bool, who: str) -> None:
    """A key is required as soon as the learning loop leaves this machine: any endpoint off loopback,
    or a session config file (a router elsewhere). ``allow_unsigned`` is the deliberate way out."""
    away = [e for e in (*(listen or ()), *(connect or ())) if not is_loopback_endpoint(e)]
    if key is not None or allow_unsigned or not (away or config_file is not None):
        return
    where = f"zenoh endpoint {away[0]}" if away else f"zenoh config {config_file}"
    # No "who:" prefix: the program's own one-line error already starts with its name.
    raise AuthError(
        f"{where} reaches beyond this machine: {who} needs the loop's shared key there for model "
        f"updates and learner requests (give its key file, or --allow-unsigned-models to go without one)"
    )


def add_session_args(ap, key_flag: str) -> None:
    """The flags every process of the loop shares for joining securely (``key_flag`` names its key file flag)."""
    ap.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="zenoh session config (JSON5: a router to join with TLS and user/password, as "
        "morph-gcs router --generate writes it); --zenoh-listen/--zenoh-connect add to it",
    )
    ap.add_argument(
        "--allow-unsigned-models",
        action="store_true",
        help=f"run without {key_flag} even when zenoh reaches beyond this machine",
    )


def session_endpoints(args, default_listen: tuple, default_connect: tuple) -> tuple[tuple | None, tuple | None]:
    """(listen, connect) from ``--zenoh-listen``/``--zenoh-connect``; without them the defaults, or, with
    ``--zenoh-config``, None: what the config file says."""
    if args.zenoh_config is not None:
        return (
            tuple(args.zenoh_listen) if args.zenoh_listen else None,
            tuple(args.zenoh_connect) if args.zenoh_connect else None,
        )
    return tuple(args.zenoh_listen or default_listen), tuple(args.zenoh_connect or default_connect)


def _json_mac(key: bytes, doc: dict) -> str:
    canonical = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return hmac.new(key, canonical, hashlib.sha256).hexdigest()


def sign_json(doc: dict, key: bytes | None) -> bytes:
    """``doc`` with a fresh ``revision``, and with ``key`` an ``hmac`` over both."""
    out = {k: v for k, v in doc.items() if k not in ("revision", "hmac")}
    out["revision"] = next_revision()
    if key is not None:
        out["hmac"] = _json_mac(key, out)
    return json.dumps(out).encode()


class Freshness:
    """The newest revision taken on each topic: a message not newer is a replay (or a stale one)."""

    def __init__(self):
        self.newest: dict[str, int] = {}

    def take(self, topic: str, revision) -> None:
        if type(revision) is not int or not 0 < revision <= MAX_REVISION:
            raise AuthError(f"{topic}: no valid revision")
        last = self.newest.get(topic, 0)
        if revision <= last:
            raise AuthError(f"{topic}: revision {revision} is not newer than {last} (a replay?)")
        self.newest[topic] = revision


def open_json(payload: bytes, key: bytes | None, fresh: Freshness | None = None, topic: str = "") -> dict:
    """A JSON message as a dict; with ``key`` only if its HMAC is valid (and, with ``fresh``, its
    revision newer than the last one on ``topic``). AuthError or ValueError otherwise."""
    doc = json.loads(payload)
    if not isinstance(doc, dict):
        raise ValueError("a bus message is a JSON object")
    mac = doc.pop("hmac", None)
    if key is None:
        return doc
    if not isinstance(mac, str) or not hmac.compare_digest(mac, _json_mac(key, doc)):
        raise AuthError(f"{topic or 'message'}: not signed with the key")
    if fresh is not None:
        fresh.take(topic, doc.get("revision"))
    return doc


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
        """ "absent" (no token and no recent heartbeat), "hung" (token but no heartbeat for HEARTBEAT_LOST_S)
        or "alive".

        A heartbeat heard within HEARTBEAT_LOST_S counts as presence even without the token: a peer killed
        and restarted declares the same token key, and the old token's removal can reach us after the new
        one's declaration (zenoh says so per route), which would leave a live peer "absent" for good."""
        now = self._clock() if now is None else now
        if not self.token:
            beat_fresh = self.last_beat is not None and now - self.last_beat <= HEARTBEAT_LOST_S
            return "alive" if beat_fresh else "absent"
        heard = max(t for t in (self.last_beat, self.token_since) if t is not None)
        if now - heard > HEARTBEAT_LOST_S:
            return "hung"
        return "alive"

    def close(self) -> None:
        undeclare_all(self._sub_token, self._sub_beat)


def pack_flight_batch(columns: dict[str, np.ndarray], meta: dict, key: bytes | None = None) -> bytes:
    """A batch of flight samples (equal-length float columns) as bundle bytes (signed with ``key``)."""
    n = {len(v) for v in columns.values()}
    if len(n) != 1:
        raise ValueError("flight batch columns must have one length")
    return pack_bundle(
        {"kind": "flight_batch", **meta}, {k: np.asarray(v, dtype=np.float64) for k, v in columns.items()}, key
    )


def unpack_flight_batch(
    blob: bytes, key: bytes | None = None, fresh: Freshness | None = None, topic: str = "flight_data"
) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, columns); with ``key`` it must be signed, and with ``fresh`` newer than the last batch
    taken on ``topic``."""
    b = read_bundle(blob, key)
    if b.meta.get("kind") != "flight_batch":
        raise ValueError(f"not a flight batch: kind {b.meta.get('kind')!r}")
    if key is not None and fresh is not None:
        fresh.take(topic, b.revision)
    return b.meta, b.arrays
