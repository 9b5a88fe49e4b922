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
from dataclasses import dataclass

import numpy as np
import zenoh

from .bundle import pack_bundle, unpack_bundle


def zenoh_config(listen: tuple[str, ...] = ("tcp/127.0.0.1:0",), connect: tuple[str, ...] = (),
                 mode: str = "peer") -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/delay", "0")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("adminspace/enabled", "true")
    return c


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

    def alive(self, role: str) -> str:
        return f"{self.root}/alive/{role}"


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
