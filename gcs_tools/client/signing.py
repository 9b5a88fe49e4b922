"""``morph-gcs signing``: MAVLink 2 signing set up on both ends, removed, or checked.

One flag names the key everywhere: ``--signing-key FILE`` (the same that every
other command signs with).

- ``setup``: the ground's end is a key file (made if missing: 32 random bytes,
  or the SHA-256 of ``--passphrase`` as MAVProxy makes it); the vehicle's end is
  SETUP_SIGNING over ``--connect``, which must reach a link the autopilot opened
  with ``--secure-gcs``, or, with ``--state-dir``, the key written straight into
  a stopped vehicle's state directory. Success is a heartbeat signed with the key.
- ``remove``: SETUP_SIGNING with the all-zero key (over a secure link), then an
  unsigned heartbeat.
- ``status``: whether the vehicle's heartbeats are unsigned, signed with the
  given key, or signed with another one.
"""

from __future__ import annotations

import time
from pathlib import Path

from autopilot.gcs.signing import SIGNING_FILE, Signing  # the vehicle's state file, which this edits
from morph_core.errors import MorphError
from morph_core.signing import (
    SigningError,
    clock_ticks,
    key_from_passphrase,
    key_id,
    new_key,
    read_key_file,
    signature_ok,
    write_key_file,
)

from .commands import vehicle_url
from .gcs_client import GcsClient, GcsError

_SETUP_TRIES = 3


def ground_key(path: Path, passphrase: str | None) -> tuple[bytes, str]:
    """(key, what happened): the key file's key, or a new one written there."""
    wanted = key_from_passphrase(passphrase) if passphrase is not None else None
    if path.exists():
        key = read_key_file(path)
        if wanted is not None and wanted != key:
            raise SigningError(f"{path} holds another key than --passphrase gives; remove it or drop --passphrase")
        return key, f"using key {key_id(key)} from {path}"
    key = wanted if wanted is not None else new_key()
    write_key_file(path, key)
    return key, f"wrote key {key_id(key)} to {path} (mode 0600)"


def _signed_with(msg, key: bytes | None) -> str:
    frame = msg.get_msgbuf()
    if not (len(frame) > 25 and frame[0] == 0xFD and frame[2] & 1):
        return "unsigned"
    if key is not None and signature_ok(key, frame):
        return "signed with this key"
    return "signed with another key" if key is not None else "signed"


def _heartbeat_kind(g: GcsClient, key: bytes | None, want: str | None, timeout_s: float) -> str:
    """The signing of the vehicle's heartbeats, once one is ``want`` (None: the first one), or of the
    last one at the deadline."""
    deadline = time.monotonic() + timeout_s
    kind = "no heartbeat"
    while time.monotonic() < deadline:
        hb = g.recv("HEARTBEAT", max(0.05, deadline - time.monotonic()))
        if hb is not None:
            kind = _signed_with(hb, key)
            if want is None or kind == want:
                return kind
    return kind


def _refusal(g: GcsClient) -> str:
    return next((t for t in reversed(g.statustexts) if "SETUP_SIGNING" in t), "")


def setup_over_link(url: str, key: bytes, timeout_s: float, sysid: int | None = 1) -> None:
    """SETUP_SIGNING to vehicle ``sysid`` (None: the first heard), then wait for a heartbeat signed with ``key``."""
    with GcsClient(url, target_system=sysid, timeout_s=timeout_s) as g:
        g.wait_heartbeat(timeout_s)
        for _ in range(_SETUP_TRIES):
            g.sign_with(None)
            g.mav.setup_signing_send(g.ts, g.tc, list(key), clock_ticks())
            g.sign_with(key, accept_unsigned=True)  # the vehicle's own refusal comes unsigned
            if _heartbeat_kind(g, key, "signed with this key", min(timeout_s, 2.5)) == "signed with this key":
                return
            if _refusal(g):
                break
    reason = _refusal(g) or "no heartbeat signed with the key came back"
    raise GcsError(
        f"the vehicle did not take the key: {reason} (SETUP_SIGNING is accepted only on a link the "
        f"autopilot opened with --secure-gcs; or use --state-dir with the vehicle stopped)"
    )


def remove_over_link(url: str, key: bytes | None, timeout_s: float, sysid: int | None = 1) -> None:
    with GcsClient(url, target_system=sysid, timeout_s=timeout_s, signing_key=key) as g:
        if key is not None:
            g.sign_with(key, accept_unsigned=True)
        g.wait_heartbeat(timeout_s)
        for _ in range(_SETUP_TRIES):
            g.mav.setup_signing_send(g.ts, g.tc, [0] * 32, 0)
            if _heartbeat_kind(g, key, "unsigned", min(timeout_s, 2.5)) == "unsigned":
                return
            if _refusal(g):
                break
    raise GcsError(
        f"the vehicle still signs: {_refusal(g) or 'no unsigned heartbeat came'} (remove it over a --secure-gcs link)"
    )


def _setup(args) -> int:
    key, note = ground_key(Path(args.key_file), args.passphrase)
    print(note)
    if args.state_dir is not None:
        path = Path(args.state_dir) / SIGNING_FILE
        signing = Signing.load(path)
        signing.set_key(key)
        print(f"vehicle: key {key_id(key)} written to {path}; start the autopilot with --state-dir {args.state_dir}")
    else:
        url = vehicle_url(args.connect, args.sysid)
        setup_over_link(url, key, args.timeout, args.sysid)
        print(f"vehicle: signs with key {key_id(key)} (set over {url})")
    print(
        f"sign from the ground with: morph-gcs --signing-key {args.key_file} ..."
        + (f"; MAVProxy: signing key {args.passphrase}" if args.passphrase else "")
    )
    return 0


def _remove(args) -> int:
    key = read_key_file(args.key_file) if args.key_file else None
    if args.state_dir is not None:
        path = Path(args.state_dir) / SIGNING_FILE
        Signing.load(path).remove_key()
        print(f"vehicle: key removed from {path}: it neither signs nor checks after its next start")
        return 0
    remove_over_link(vehicle_url(args.connect, args.sysid), key, args.timeout, args.sysid)
    print("vehicle: signing off (it neither signs nor checks frames now)")
    return 0


def _status(args) -> int:
    key = read_key_file(args.key_file) if args.key_file else None
    with GcsClient(vehicle_url(args.connect, args.sysid), target_system=args.sysid, timeout_s=args.timeout) as g:
        kind = _heartbeat_kind(g, key, None, args.timeout)
    if kind == "no heartbeat":
        raise GcsError(f"no heartbeat from the vehicle within {args.timeout:g} s")
    print(f"vehicle heartbeats: {kind}")
    return 0


def add_commands(sub, vehicle) -> None:
    s = sub.add_parser(
        "signing",
        parents=[vehicle],
        help="MAVLink 2 signing: setup | remove | status, with the key of --signing-key FILE",
    )
    s.add_argument(
        "action",
        choices=["setup", "remove", "status"],
        help="setup: the key on both ends; remove: signing off on the vehicle (a secure link); "
        "status: how the vehicle's heartbeats are signed",
    )
    s.add_argument(
        "--passphrase",
        default=None,
        help="setup: derive the key as SHA-256 of this (MAVProxy's `signing key PASSPHRASE` gives the "
        "same); default: 32 random bytes",
    )
    s.add_argument(
        "--state-dir",
        default=None,
        help="write the vehicle's end into this autopilot state directory instead of sending it (the vehicle stopped)",
    )
    s.set_defaults(func=_dispatch)


def _dispatch(args) -> int:
    args.key_file = getattr(args, "signing_key", None)  # --signing-key FILE, before or after the subcommand
    if args.action == "setup" and not args.key_file:
        raise MorphError(
            "signing setup needs --signing-key FILE (where the ground's key is, or is to be written; "
            "setup makes it, mode 0600, if missing)"
        )
    return {"setup": _setup, "remove": _remove, "status": _status}[args.action](args)
