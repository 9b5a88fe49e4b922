"""A secured zenoh router for a learning loop across machines: TLS, user/password, access control.

``morph-gcs router --generate DIR`` writes, from a certificate the operator's
CA signed for the router's host name or address:

- ``router.json5``: router mode, TLS only (``transport/link/protocols``), the
  server certificate and key, the user/password dictionary, and access
  control with default deny: each role may write only its own keys, and every
  authenticated role may read ``morph/**``;
- ``credentials.txt``: one ``user:password`` line per role (random passwords;
  zenoh 1.10 reads them in clear, so the file is mode 0600);
- ``autopilot.json5``, ``learner.json5``, ``gcs.json5``: client mode,
  connecting to the router over TLS, the CA to check it with, the role's user
  and password (mode 0600: they hold a password).

A peer without credentials cannot open a session with this router (measured
with eclipse-zenoh 1.10.2: no user, a wrong password, or no CA to check the
router's certificate all fail at open), so it cannot publish or query
``morph/**``; a role with credentials cannot write another role's keys.
Paths in the files are absolute, because zenoh resolves them against the
process's working directory.
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path

from morph_core.atomic import write_atomic
from morph_core.errors import MorphError

ROLES = ("autopilot", "learner", "gcs")
DEFAULT_PORT = 7447
SECRET_MODE = 0o600
_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
_ASK = ["declare_subscriber", "query", "reply", "declare_liveliness_subscriber", "liveliness_query"]
# What each role may write (under morph/<sysid>/): puts, its liveliness token, the queryables it answers.
WRITES = {
    "autopilot": {
        "put": ["flight_data", "model/status", "heartbeat/autopilot"],
        "liveliness_token": ["alive/autopilot"],
        "declare_queryable": ["model/current"],
    },
    "learner": {
        "put": ["model/update", "heartbeat/learner"],
        "liveliness_token": ["alive/learner"],
        "declare_queryable": ["learner/status"],
    },
    "gcs": {"put": ["model/update", "learner/retrain"]},
}


class RouterConfigError(MorphError):
    """The router's certificate files are missing, or the output cannot be written."""


def access_control() -> dict:
    """Default deny; every role reads morph/**; each role writes only its own keys."""
    rules = [
        {"id": "see", "messages": _ALL_MESSAGES, "flows": ["egress"], "permission": "allow", "key_exprs": ["morph/**"]},
        {"id": "ask", "messages": _ASK, "flows": ["ingress"], "permission": "allow", "key_exprs": ["morph/**"]},
    ]
    policies = [{"rules": ["see", "ask"], "subjects": list(ROLES)}]
    for role, writes in WRITES.items():
        ids = []
        for message, keys in writes.items():
            rule_id = f"{role}_{message}"
            rules.append(
                {
                    "id": rule_id,
                    "messages": [message],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [f"morph/*/{k}" for k in keys],
                }
            )
            ids.append(rule_id)
        policies.append({"rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "usernames": [role]} for role in ROLES],
        "policies": policies,
    }


def router_config(listen: str, cert: Path, key: Path, credentials: Path) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "transport": {
            "link": {"protocols": ["tls"], "tls": {"listen_certificate": str(cert), "listen_private_key": str(key)}},
            "auth": {"usrpwd": {"dictionary_file": str(credentials)}},
        },
        "access_control": access_control(),
    }


def client_config(connect: str, ca: Path, user: str, password: str) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "transport": {
            "link": {"protocols": ["tls"], "tls": {"root_ca_certificate": str(ca)}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }


def _need(path: Path, what: str) -> Path:
    path = Path(path).resolve()
    if not path.is_file():
        raise RouterConfigError(f"{what} {path} does not exist")
    return path


def generate(
    out_dir: Path, *, host: str, cert: Path, key: Path, ca: Path, port: int = DEFAULT_PORT, listen: str | None = None
) -> dict[str, Path]:
    """Write the router's and every role's config into ``out_dir``; returns {name: path}.

    ``host`` is how the other machines reach the router (its certificate must name it);
    the router listens there too unless ``listen`` says otherwise."""
    cert, key, ca = _need(cert, "router certificate"), _need(key, "router private key"), _need(ca, "CA certificate")
    if not host or "/" in host or " " in host:
        raise RouterConfigError(f"--host must be a host name or address, got {host!r}")
    if not 0 < port < 65536:
        raise RouterConfigError(f"port {port} out of range")
    out_dir = Path(out_dir).resolve()
    address = f"[{host}]" if ":" in host else host
    endpoint = f"tls/{address}:{port}"
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    written = {}
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        credentials = out_dir / "credentials.txt"
        write_atomic(credentials, "".join(f"{r}:{p}\n" for r, p in passwords.items()).encode(), mode=SECRET_MODE)
        written["credentials"] = credentials
        router = out_dir / "router.json5"
        write_atomic(router, _json(router_config(listen or endpoint, cert, key, credentials)), mode=SECRET_MODE)
        written["router"] = router
        for role in ROLES:
            path = out_dir / f"{role}.json5"
            write_atomic(path, _json(client_config(endpoint, ca, role, passwords[role])), mode=SECRET_MODE)
            written[role] = path
    except OSError as exc:
        raise RouterConfigError(f"cannot write the router configs into {out_dir}: {exc.strerror}") from None
    return written


def _json(doc: dict) -> bytes:
    return (json.dumps(doc, indent=2) + "\n").encode()
