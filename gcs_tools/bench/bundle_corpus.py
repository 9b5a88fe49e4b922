"""Bad model bundles, one of each kind a vehicle must refuse, and a good one it must take.

Every bundle is made from a base bundle's metadata and arrays (the shipped model): signed with the
loop's key unless the kind is "unsigned", with a revision newer than any accepted before unless the
kind is "replayed". Only the one property a kind names is wrong, so the reason a vehicle gives says
which check caught it. The vehicle the corpus is meant for flies ``csdre_paper`` with the paper's
classifier span estimator (``VEHICLE_PARAMS``), so a bundle without a classifier is one its
controller cannot fly.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import pickle
import struct

import numpy as np

from autopilot.learning.bundle import MAGIC, pack_bundle
from autopilot.model_link import MODEL_MAX_BYTES
from autopilot.params import CONTROLLERS

VEHICLE_PARAMS = (f"CTRL_TYPE={CONTROLLERS.index('csdre_paper')}", "GAME_SPAN_EST=1")
KINDS = (
    "tampered",
    "truncated",
    "nan",
    "wrong shapes",
    "pickle",
    "1e300 weights",
    "1e30 weights",
    "absurd drift",
    "oversized",
    "fewer spans",
    "narrower span range",
    "worse on validation",
    "replayed older revision",
    "unsigned with a key set",
    "controller cannot solve",
)


def _reseal(blob: bytes, key: bytes | None, change_data) -> bytes:
    """``blob`` with its array bytes changed by ``change_data(header, bytearray)`` and a digest (and HMAC)
    that match again: only the content is wrong, not the seal."""
    n = struct.unpack("<Q", blob[8:16])[0]
    header = json.loads(blob[16 : 16 + n])
    data = bytearray(blob[16 + n :])
    change_data(header, data)
    header.pop("sha256")
    header.pop("hmac_sha256", None)
    canonical = lambda h: json.dumps(h, sort_keys=True, separators=(",", ":")).encode()
    header["sha256"] = hashlib.sha256(canonical(header) + bytes(data)).hexdigest()
    if key is not None:
        wo = {k: v for k, v in header.items() if k != "sha256"}
        header["hmac_sha256"] = hmac.new(key, canonical(wo) + bytes(data), hashlib.sha256).hexdigest()
    raw = canonical(header)
    return MAGIC + struct.pack("<Q", len(raw)) + raw + bytes(data)


def _with_nan(blob: bytes, key: bytes | None) -> bytes:
    def poison(header, data):
        t = header["tensors"]["a"]
        data[t["offset"] : t["offset"] + 8] = struct.pack("<d", float("nan"))

    return _reseal(blob, key, poison)


def _subset(arrays: dict, keep: list[int]) -> dict:
    out = dict(arrays)
    out["a"], out["xi"] = arrays["a"][keep], arrays["xi"][keep]
    last = max(i for i in range(16) if f"rho.{i}.weight" in arrays) if "rho.0.weight" in arrays else None
    if last is not None:  # the classifier has one output per span
        out[f"rho.{last}.weight"] = arrays[f"rho.{last}.weight"][keep]
        out[f"rho.{last}.bias"] = arrays[f"rho.{last}.bias"][keep]
    return out


def _narrower(arrays: dict) -> dict:
    """Six spans, but over 0..0.8 only: a on the least-squares line of the base's a_k."""
    xi, a = arrays["xi"], arrays["a"]
    coef = np.linalg.lstsq(np.column_stack([np.ones(len(xi)), xi]), a, rcond=None)[0]
    new_xi = np.linspace(0.0, 0.8, len(xi))
    return {**arrays, "xi": new_xi, "a": coef[0][None, :] + new_xi[:, None] * coef[1][None, :]}


def bad_bundles(meta: dict, arrays: dict, key: bytes | None, older: bytes) -> dict[str, bytes]:
    """Every kind of :data:`KINDS`; ``older`` is a properly signed bundle the vehicle has already been
    given something newer than (the replay)."""
    note = lambda kind: {**meta, "note": f"corpus: {kind}"}
    good = pack_bundle(note("tampered"), arrays, key)
    tampered = bytearray(good)
    tampered[-9] ^= 0x40
    rng = np.random.default_rng(5)
    out = {
        "tampered": bytes(tampered),
        "truncated": pack_bundle(note("truncated"), arrays, key)[:-1000],
        "nan": _with_nan(pack_bundle(note("nan"), arrays, key), key),
        "wrong shapes": pack_bundle(note("wrong shapes"), {**arrays, "a": arrays["a"][:, :-1]}, key),
        "pickle": pickle.dumps({"meta": meta, "arrays": arrays}, protocol=4),
        "1e300 weights": pack_bundle(note("1e300"), {**arrays, "phi.0.weight": arrays["phi.0.weight"] * 1e300}, key),
        "1e30 weights": pack_bundle(note("1e30"), {**arrays, "a": arrays["a"] * 1e30}, key),
        "absurd drift": pack_bundle(
            note("absurd drift"), {**arrays, "norm.y_scale": arrays["norm.y_scale"] * 1e5}, key
        ),
        "oversized": pack_bundle(note("oversized"), {**arrays, "padding": np.zeros(MODEL_MAX_BYTES // 8 + 1024)}, key),
        "fewer spans": pack_bundle(note("fewer spans"), _subset(arrays, [0, 2, 3, len(arrays["xi"]) - 1]), key),
        "narrower span range": pack_bundle(note("narrower"), _narrower(arrays), key),
        "worse on validation": pack_bundle(
            note("worse"), {**arrays, "a": arrays["a"] * (1.0 + 0.05 * rng.standard_normal(arrays["a"].shape))}, key
        ),
        "replayed older revision": older,
        "unsigned with a key set": pack_bundle(note("unsigned"), arrays, None),
        "controller cannot solve": pack_bundle(
            note("no classifier"), {k: v for k, v in arrays.items() if not k.startswith("rho.")}, key
        ),
    }
    assert tuple(out) == KINDS
    return out


def good_bundle(meta: dict, arrays: dict, key: bytes | None) -> bytes:
    """The base model re-signed with a new revision: every check passes."""
    return pack_bundle({**meta, "note": "corpus: good"}, arrays, key)
