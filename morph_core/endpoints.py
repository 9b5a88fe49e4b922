"""Endpoint URLs (``scheme:HOST:PORT``) and UDP sockets, one way for every process."""

from __future__ import annotations

import socket

from .errors import MorphError


def parse_endpoint(url: str, schemes: tuple[str, ...], error: type[MorphError], what: str) -> tuple[str, str, int]:
    """(scheme, host, port) of ``url``; ``error`` naming the accepted forms otherwise."""
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in schemes or not host or not port.isdigit() or int(port) > 65535:
        forms = ", ".join(f"{s}:HOST:PORT" for s in schemes)
        raise error(f"{what} must look like {forms}, got {url!r}")
    return scheme, host, int(port)


def bound_udp(host: str, port: int, error: type[MorphError], url: str) -> socket.socket:
    """A non-blocking UDP socket bound to (host, port); port 0 takes a free one."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise error(f"cannot listen on {url}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


def connected_udp(host: str, port: int, error: type[MorphError], url: str) -> socket.socket:
    """A non-blocking UDP socket connected to (host, port).

    The kernel then delivers only datagrams from that address and port, and the
    socket is bound to the one local address that routes there (loopback for a
    loopback peer), never to every interface.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.connect((host, port))
    except OSError as exc:
        sock.close()
        raise error(f"cannot reach {url}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    return sock
