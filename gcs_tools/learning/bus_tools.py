"""The learning loop from the ground: the vehicle's model, the learner, and a zenoh router.

``morph-gcs model current|push|status`` and ``morph-gcs learner status|retrain``
join the vehicle's zenoh network (``--zenoh tcp/HOST:PORT``, the autopilot's
endpoint or a router; or ``--zenoh-config FILE`` for a secured router);
``morph-gcs router`` runs a zenoh router, for a learner on another machine when
no ``zenohd`` is installed, plain or from a config (:mod:`.router_config`).
With ``--key-file`` verdicts are checked and retrain requests signed.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import zenoh

from autopilot.learning.bundle import BundleError, unpack_bundle
from autopilot.learning.bus import (
    AuthError,
    Keys,
    listening_locators,
    open_json,
    open_session,
    sign_json,
    wait_matching,
)
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError


class BusError(MorphError):
    """Nobody answered on the zenoh network."""


@contextmanager
def joined(endpoints: str | list[str] | tuple[str, ...] | None, config_file: Path | None = None):
    """A zenoh session joined to ``endpoints`` (the autopilot's, or a router), or to what ``config_file`` says
    (its connect endpoints, its credentials; ``endpoints`` are added to them), closed on exit."""
    endpoints = [endpoints] if isinstance(endpoints, str) else list(endpoints or ())
    if config_file is not None:
        session = open_session(listen=None, connect=tuple(endpoints) or None, mode=None, config_file=config_file)
    else:
        session = open_session(connect=tuple(endpoints))
    try:
        yield session
    finally:
        session.close()


@dataclass(frozen=True)
class Bus:
    """Where and how ``morph-gcs`` joins: endpoints (the autopilot's or a router), or a config file (None
    endpoints: the config's own), or both; the shared key if any."""

    endpoints: tuple[str, ...] | None = ("tcp/127.0.0.1:7447",)
    config_file: Path | None = None
    key: bytes | None = None

    def join(self):
        return joined(self.endpoints, self.config_file)


def verdict(payload: bytes, key: bytes | None) -> dict | None:
    """A model/status payload as a dict; None for bytes that are not a verdict, or, with a key, one
    not signed with it."""
    try:
        doc = open_json(payload, key)
    except (AuthError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(doc.get("accepted"), bool):
        return None
    doc.setdefault("reason", "")
    return doc


def matching(entity: zenoh.Publisher | zenoh.Querier) -> bool:
    """Whether a publisher or querier has a match now (zenoh's stub types ``matching_status`` as a bool; at
    run time it is a MatchingStatus)."""
    return cast(zenoh.MatchingStatus, entity.matching_status).matching


def _wait_matching(entity, timeout_s: float, what: str) -> None:
    if not wait_matching(entity, timeout_s):
        raise BusError(f"no {what} on the zenoh network within {timeout_s:g} s (is it running, is --zenoh right?)")


def query(session: zenoh.Session, key: str, timeout_s: float, what: str) -> bytes:
    querier = session.declare_querier(key, timeout=timeout_s)
    try:
        _wait_matching(querier, timeout_s, what)
        for reply in querier.get():
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
    finally:
        querier.undeclare()
    raise BusError(f"the {what} did not answer on {key}")


def model_current(bus: Bus, sysid: int, out: Path | None, timeout_s: float) -> dict:
    with bus.join() as s:
        blob = query(s, Keys(sysid).model_current, timeout_s, "vehicle")
    try:
        meta, arrays, digest = unpack_bundle(blob, bus.key)
    except BundleError as exc:
        raise BusError(f"the model the vehicle answered with is unusable: {exc}") from None
    if out is not None:
        write_atomic(out, blob)
    return {
        "sha256": digest,
        "spans": [float(x) for x in arrays["xi"]],
        "bytes": len(blob),
        "update": meta.get("update"),
        "created": meta.get("created"),
        "saved": str(out) if out else None,
    }


def verdict_is_for(v: dict, digest: str, size_bytes: int) -> bool:
    """Whether a vehicle's verdict answers the bundle of ``digest`` (its content hash; "" if it does not unpack
    here) and ``size_bytes``: by digest, or, for an update refused unread for its size (no digest then), by size."""
    if not digest or v.get("digest") == digest:
        return True
    return not v.get("digest") and v.get("size_bytes") == size_bytes


def model_push(bus: Bus, sysid: int, bundle: Path, timeout_s: float) -> dict:
    """Publish a bundle as a model update and return the vehicle's verdict."""
    try:
        blob = bundle.read_bytes()
    except OSError as exc:
        raise BusError(f"model push: cannot read {bundle}: {exc.strerror or exc}") from None
    try:
        digest = unpack_bundle(blob)[2]
    except BundleError as exc:
        digest = ""  # still sent: the vehicle's own refusal is what a user wants to see
        print(f"note: {bundle} does not unpack here ({exc})")
    keys = Keys(sysid)
    verdicts: list[dict] = []

    def on_status(sample):
        v = verdict(bytes(sample.payload.to_bytes()), bus.key)
        if v is not None:
            verdicts.append(v)

    with bus.join() as s:
        sub = s.declare_subscriber(keys.model_status, on_status)
        pub = s.declare_publisher(keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            _wait_matching(pub, timeout_s, "vehicle subscribed to model updates")
            pub.put(blob)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                mine = [v for v in verdicts if v is not None and verdict_is_for(v, digest, len(blob))]
                if mine:
                    return mine[-1]
                time.sleep(0.05)
        finally:
            pub.undeclare()
            sub.undeclare()
    raise BusError(f"no verdict from the vehicle within {timeout_s:g} s")


def model_status(bus: Bus, sysid: int, seconds: float, emit) -> int:
    """Print every verdict the vehicle publishes for ``seconds`` (0: until interrupted); with a key,
    only verdicts signed with it."""
    count = [0]

    def on_status(sample):
        v = verdict(bytes(sample.payload.to_bytes()), bus.key)
        if v is not None:
            count[0] += 1
            emit(v)

    with bus.join() as s:
        sub = s.declare_subscriber(Keys(sysid).model_status, on_status)
        try:
            end = time.monotonic() + seconds if seconds > 0 else float("inf")
            while time.monotonic() < end:
                time.sleep(0.1)
        finally:
            sub.undeclare()
    return count[0]


LEARNER_STATUS_KEYS = ("model", "batches", "adaptations", "retrains", "published", "buffered")


def learner_status(bus: Bus, sysid: int, timeout_s: float) -> dict:
    with bus.join() as s:
        reply = query(s, Keys(sysid).learner_status, timeout_s, "learner")
    try:
        doc = json.loads(reply)
    except (ValueError, UnicodeDecodeError):
        doc = None
    if not isinstance(doc, dict) or any(k not in doc for k in LEARNER_STATUS_KEYS):
        raise BusError(f"the learner's answer on {Keys(sysid).learner_status} is not a learner status")
    return doc


def learner_retrain(bus: Bus, sysid: int, iterations: int | None, timeout_s: float) -> None:
    with bus.join() as s:
        pub = s.declare_publisher(Keys(sysid).learner_retrain, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            _wait_matching(pub, timeout_s, "learner")
            pub.put(sign_json({"iterations": iterations} if iterations else {}, bus.key))
            time.sleep(0.2)  # let the put leave before the session closes
        finally:
            pub.undeclare()


def run_router(listen: list[str] | None, stop, config_file: Path | None = None) -> None:
    """A zenoh router (a Python session in router mode) until ``stop()`` is true: on ``listen``, or
    as ``config_file`` says (listen endpoints, TLS, users, access control)."""
    session = open_session(
        listen=tuple(listen) if listen else None,
        connect=None if config_file else (),
        mode="router",
        config_file=config_file,
    )
    try:
        print(f"router: listening on {' '.join(listening_locators(session))}; Ctrl-C stops", flush=True)
        while not stop():
            time.sleep(0.2)
    finally:
        session.close()
