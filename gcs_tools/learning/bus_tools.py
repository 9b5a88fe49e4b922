"""The learning loop from the ground: the vehicle's model, the learner, and a zenoh router.

``morph-gcs model current|push|status`` and ``morph-gcs learner status|retrain``
join the vehicle's zenoh network (``--zenoh tcp/HOST:PORT``, the autopilot's
endpoint or a router); ``morph-gcs router`` runs a zenoh router, for a learner
on another machine when no ``zenohd`` is installed.
"""
from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path

import zenoh

from autopilot.learning.bundle import BundleError, unpack_bundle
from autopilot.learning.bus import Keys, listening_locators, wait_matching, zenoh_config
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError


class BusError(MorphError):
    """Nobody answered on the zenoh network."""


@contextmanager
def joined(endpoint: str):
    try:
        session = zenoh.open(zenoh_config(connect=(endpoint,)))
    except zenoh.ZError as exc:
        raise BusError(f"cannot join zenoh at {endpoint}: {exc}") from None
    try:
        yield session
    finally:
        session.close()


def _wait_matching(entity, timeout_s: float, what: str) -> None:
    if not wait_matching(entity, timeout_s):
        raise BusError(f"no {what} on the zenoh network (is it running, is --zenoh right?)")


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


def model_current(endpoint: str, sysid: int, out: Path | None, timeout_s: float) -> dict:
    with joined(endpoint) as s:
        blob = query(s, Keys(sysid).model_current, timeout_s, "vehicle")
    meta, arrays, digest = unpack_bundle(blob)
    if out is not None:
        write_atomic(out, blob)
    return {"sha256": digest, "spans": [float(x) for x in arrays["xi"]], "bytes": len(blob),
            "update": meta.get("update"), "created": meta.get("created"), "saved": str(out) if out else None}


def model_push(endpoint: str, sysid: int, bundle: Path, timeout_s: float) -> dict:
    """Publish a bundle as a model update and return the vehicle's verdict."""
    blob = bundle.read_bytes()
    try:
        digest = unpack_bundle(blob)[2]
    except BundleError as exc:
        digest = ""          # still sent: the vehicle's own refusal is what a user wants to see
        print(f"note: {bundle} does not unpack here ({exc})")
    keys = Keys(sysid)
    verdicts: list[dict] = []
    with joined(endpoint) as s:
        sub = s.declare_subscriber(keys.model_status, lambda smp: verdicts.append(json.loads(smp.payload.to_string())))
        pub = s.declare_publisher(keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            _wait_matching(pub, timeout_s, "vehicle subscribed to model updates")
            pub.put(blob)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                mine = [v for v in verdicts if not digest or v.get("digest") == digest]
                if mine:
                    return mine[-1]
                time.sleep(0.05)
        finally:
            pub.undeclare()
            sub.undeclare()
    raise BusError(f"no verdict from the vehicle within {timeout_s:g} s")


def model_status(endpoint: str, sysid: int, seconds: float, emit) -> int:
    """Print every verdict the vehicle publishes for ``seconds`` (0: until interrupted)."""
    count = [0]

    def on_status(sample):
        count[0] += 1
        emit(json.loads(sample.payload.to_string()))

    with joined(endpoint) as s:
        sub = s.declare_subscriber(Keys(sysid).model_status, on_status)
        try:
            end = time.monotonic() + seconds if seconds > 0 else float("inf")
            while time.monotonic() < end:
                time.sleep(0.1)
        finally:
            sub.undeclare()
    return count[0]


def learner_status(endpoint: str, sysid: int, timeout_s: float) -> dict:
    with joined(endpoint) as s:
        return json.loads(query(s, Keys(sysid).learner_status, timeout_s, "learner"))


def learner_retrain(endpoint: str, sysid: int, iterations: int | None, timeout_s: float) -> None:
    with joined(endpoint) as s:
        pub = s.declare_publisher(Keys(sysid).learner_retrain, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            _wait_matching(pub, timeout_s, "learner")
            pub.put(json.dumps({"iterations": iterations} if iterations else {}))
            time.sleep(0.2)        # let the put leave before the session closes
        finally:
            pub.undeclare()


def run_router(listen: list[str], stop) -> None:
    """A zenoh router (a Python session in router mode) until ``stop()`` is true."""
    try:
        session = zenoh.open(zenoh_config(listen=tuple(listen), mode="router"))
    except zenoh.ZError as exc:
        raise BusError(f"cannot start a router on {' '.join(listen)}: {exc}") from None
    try:
        print(f"router: listening on {' '.join(listening_locators(session))}; Ctrl-C stops", flush=True)
        while not stop():
            time.sleep(0.2)
    finally:
        session.close()
