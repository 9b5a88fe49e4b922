"""Model bundles: JSON metadata plus raw little-endian arrays in one file. Never a pickle.

Layout: ``MAGIC`` (8 bytes), header length (8 bytes, little-endian), the
header (UTF-8 JSON), then the array bytes. The header lists every array's
dtype, shape and byte range, the metadata, a revision, a SHA-256 over
header-less-digest and data, and optionally an HMAC-SHA256 with a shared key.
Loading parses JSON and copies bytes into numpy arrays of allow-listed dtypes:
a bundle from the network cannot run code.

The revision is the wall clock in nanoseconds when the bundle was packed,
strictly increasing within a process (:func:`next_revision`); it is covered by
the digest and the HMAC, so whoever holds the key orders the bundles, and a
receiver that keeps the newest revision it took refuses a replay of an older
one. Bundles from before revisions read as revision 0.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morph_core.atomic import write_atomic
from morph_core.errors import MorphError

MAGIC = b"MORPHB1\n"
FORMAT_VERSION = 1
MAX_HEADER_BYTES = 1 << 20
_DTYPES: dict[str, np.dtype] = {"float32": np.dtype("<f4"), "float64": np.dtype("<f8"), "int64": np.dtype("<i8")}


MAX_REVISION = (1 << 63) - 1


class BundleError(MorphError):
    """A bundle is malformed, truncated, tampered with, unsigned when it must be, or not finite."""


class BundleAuthError(BundleError):
    """A bundle is not signed with the configured key (no HMAC, or a wrong one)."""


_revision_lock = threading.Lock()
_last_revision = 0


def next_revision() -> int:
    """Nanoseconds of the wall clock, strictly increasing within this process."""
    global _last_revision
    with _revision_lock:
        _last_revision = max(_last_revision + 1, time.time_ns())
        return _last_revision


@dataclass(frozen=True)
class Bundle:
    meta: dict
    arrays: dict
    digest: str
    revision: int  # 0: packed before bundles had revisions


def _canonical(header: dict) -> bytes:
    return json.dumps(header, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _digest(header_wo: dict, data: bytes) -> str:
    return hashlib.sha256(_canonical(header_wo) + data).hexdigest()


def _mac(key: bytes, header_wo: dict, data: bytes) -> str:
    return hmac.new(key, _canonical(header_wo) + data, hashlib.sha256).hexdigest()


def read_key(path: str | Path | None) -> bytes | None:
    """The shared HMAC key from a file (surrounding whitespace dropped); None without a file.

    An empty key file is an error: signing with it would silently mean no signature."""
    if path is None:
        return None
    key = Path(path).read_bytes().strip()
    if not key:
        raise BundleError(f"key file {path} is empty")
    return key


def pack_bundle(
    meta: dict, arrays: dict[str, np.ndarray], key: bytes | None = None, revision: int | None = None
) -> bytes:
    """The bytes of a bundle holding ``meta`` (JSON-able) and ``arrays`` (finite numbers), with
    ``revision`` (default: :func:`next_revision`)."""
    tensors, chunks, offset = {}, [], 0
    for name in sorted(arrays):
        a = np.asarray(arrays[name])
        kind = {np.dtype("float32"): "float32", np.dtype("float64"): "float64", np.dtype("int64"): "int64"}.get(a.dtype)
        if kind is None:
            raise BundleError(f"array {name!r}: dtype {a.dtype} not allowed (float32, float64, int64)")
        if kind != "int64" and not np.all(np.isfinite(a)):
            raise BundleError(f"array {name!r} has non-finite values")
        raw = np.ascontiguousarray(a, dtype=_DTYPES[kind]).tobytes()
        tensors[name] = {"dtype": kind, "shape": list(a.shape), "offset": offset, "nbytes": len(raw)}
        chunks.append(raw)
        offset += len(raw)
    data = b"".join(chunks)
    revision = next_revision() if revision is None else int(revision)
    if not 0 <= revision <= MAX_REVISION:
        raise BundleError(f"revision {revision} out of range")
    header = {"format": FORMAT_VERSION, "meta": meta, "tensors": tensors, "revision": revision}
    header["sha256"] = _digest(header, data)
    if key is not None:
        header["hmac_sha256"] = _mac(key, {k: v for k, v in header.items() if k != "sha256"}, data)
    hbytes = _canonical(header)
    return MAGIC + struct.pack("<Q", len(hbytes)) + hbytes + data


def unpack_bundle(blob: bytes, key: bytes | None = None) -> tuple[dict, dict[str, np.ndarray], str]:
    """(meta, arrays, sha256) from bundle bytes; BundleError with the reason otherwise.

    With ``key`` the bundle must carry a valid HMAC.
    """
    b = read_bundle(blob, key)
    return b.meta, b.arrays, b.digest


def read_bundle(blob: bytes, key: bytes | None = None) -> Bundle:
    """The whole bundle, its revision too (see :func:`unpack_bundle`)."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise BundleError("a bundle is bytes")
    blob = bytes(blob)
    if blob[:2] == b"PK" or blob[:1] == b"\x80":
        raise BundleError("this is a zip/npz or pickle, not a model bundle (pickles are never loaded)")
    if len(blob) < 16 or blob[:8] != MAGIC:
        raise BundleError("not a model bundle (bad magic)")
    (hlen,) = struct.unpack("<Q", blob[8:16])
    if hlen > MAX_HEADER_BYTES or 16 + hlen > len(blob):
        raise BundleError("bundle truncated or header length absurd")
    try:
        header = json.loads(
            blob[16 : 16 + hlen].decode("utf-8"),
            parse_constant=lambda c: (_ for _ in ()).throw(BundleError(f"{c} in header")),
        )
    except (UnicodeDecodeError, ValueError) as exc:
        raise BundleError(f"bundle header is not JSON: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_VERSION:
        raise BundleError(f"unsupported bundle format {header.get('format') if isinstance(header, dict) else '?'}")
    for k in ("meta", "tensors", "sha256"):
        if k not in header:
            raise BundleError(f"bundle header lacks {k!r}")
    data = blob[16 + hlen :]
    digest = header.pop("sha256")
    mac = header.pop("hmac_sha256", None)
    if not hmac.compare_digest(str(digest), _digest(header, data)):
        raise BundleError("SHA-256 mismatch: the bundle was altered or truncated")
    if key is not None:
        if mac is None:
            raise BundleAuthError("bundle is not signed, and a key is configured")
        if not hmac.compare_digest(str(mac), _mac(key, header, data)):
            raise BundleAuthError("HMAC mismatch: wrong key or altered bundle")
    arrays, end = {}, 0
    tensors = header["tensors"]
    if not isinstance(tensors, dict):
        raise BundleError("bundle tensors must be a table")
    for name, t in sorted(tensors.items(), key=lambda kv: kv[1].get("offset", -1) if isinstance(kv[1], dict) else -1):
        try:
            dtype = _DTYPES[t["dtype"]]
            shape = tuple(int(n) for n in t["shape"])
            offset, nbytes = int(t["offset"]), int(t["nbytes"])
        except (KeyError, TypeError, ValueError):
            raise BundleError(f"array {name!r}: bad descriptor {t!r}") from None
        if any(n < 0 for n in shape) or nbytes != int(np.prod(shape)) * dtype.itemsize or offset != end:
            raise BundleError(f"array {name!r}: shape, size and offset disagree")
        end = offset + nbytes
        if end > len(data):
            raise BundleError("bundle truncated")
        a = np.frombuffer(data, dtype=dtype, count=int(np.prod(shape)), offset=offset).reshape(shape).copy()
        if dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise BundleError(f"array {name!r} has non-finite values")
        arrays[name] = a
    if end != len(data):
        raise BundleError("bundle has trailing bytes")
    revision = header.get("revision", 0)
    if type(revision) is not int or not 0 <= revision <= MAX_REVISION:
        raise BundleError(f"bundle revision {revision!r} is not a whole number 0..2^63-1")
    return Bundle(header["meta"], arrays, digest, revision)


def save_bundle(path: str | Path, meta: dict, arrays: dict[str, np.ndarray], key: bytes | None = None) -> str:
    """Write atomically; returns the bundle's content SHA-256 (the one loading reports)."""
    blob = pack_bundle(meta, arrays, key)
    write_atomic(path, blob)
    return unpack_bundle(blob, key)[2]


def load_bundle(path: str | Path, key: bytes | None = None):
    try:
        blob = Path(path).read_bytes()
    except OSError as exc:
        raise BundleError(f"cannot read bundle {path}: {exc.strerror}") from None
    return unpack_bundle(blob, key)
