"""GCS transports: ``udpout:``, ``udpin:`` and ``tcpin:`` links, each with its own parser.

Every link keeps its own MAVLink codecs (sequence numbers are per link) and
reports the frames it received; the vehicle loop selects on all of them.
``pack`` and ``parse`` are the only ways frames go out and come in: there
frames are signed and checked (:mod:`autopilot.gcs.signing`) and logged.

Sockets: a udpout link's socket is connected to its ground station, so the
kernel delivers only that address's datagrams, and it is bound to the one
local address that routes there; udpin and tcpin links bind exactly the host
their URL names (``0.0.0.0`` only when the URL says so).
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import struct
import time
from typing import BinaryIO

from morph_core.endpoints import bound_udp, connected_udp, parse_endpoint
from morph_core.errors import MorphError
from morph_core.signing import loggable
from morph_core.simlink import new_mavlink, parse_datagram, sanitized

from .signing import Signing

log = logging.getLogger("autopilot.gcs")

VEHICLE_SYSTEM_ID = 1  # the default; --sysid sets another
VEHICLE_COMPONENT_ID = 1
_MAX_UDP_PEERS = 8
_PEER_TTL_S = 30.0
_TCP_READ_BYTES = 2048  # per connection and turn: bounds the frames one read can hold


class LinkError(MorphError):
    """A GCS link URL is malformed or cannot be opened."""


class TelemetryLog:
    """A .tlog: every frame in and out, each after an 8-byte big-endian microsecond timestamp."""

    def __init__(self, fh: BinaryIO):
        self.fh = fh

    def write(self, data: bytes) -> None:
        self.fh.write(struct.pack(">Q", int(time.time() * 1e6)) + data)

    def close(self) -> None:
        self.fh.close()


class Link:
    """One GCS endpoint. ``sockets()`` for select, ``read(sock)`` for frames, ``send(data)``.

    ``signing`` is the vehicle's (shared by all links), ``link_id`` this link's id in
    the signatures it sends, ``secure`` whether the operator declared it a secure link
    (SETUP_SIGNING and unsigned frames accepted on it).
    """

    def __init__(
        self,
        url: str,
        tlog: TelemetryLog | None = None,
        system_id: int = VEHICLE_SYSTEM_ID,
        *,
        signing: Signing | None = None,
        link_id: int = 0,
        secure: bool = False,
    ):
        self.url = url
        self.tlog = tlog
        self.system_id = system_id
        self.signing = signing
        self.link_id = link_id
        self.secure = secure
        self.mav = new_mavlink(system_id, VEHICLE_COMPONENT_ID)  # packs (and signs)
        self._rx = new_mavlink(system_id, VEHICLE_COMPONENT_ID)  # parses; never holds the key
        self.last_heartbeat_s: float | None = None
        self.bad_frames = 0
        self.received = 0
        self.refused = 0
        self.sent = 0

    def pack(self, msg) -> bytes:
        if self.signing is not None:
            self.signing.prepare(self.mav, self.link_id)
        try:
            data = msg.pack(self.mav)
        except struct.error:  # a float beyond float32 (an absurd state): send it as +-inf
            data = sanitized(msg).pack(self.mav)
        if self.signing is not None:
            self.signing.packed(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send_msg(self, msg) -> None:
        self.send(self.pack(msg))

    # what each kind of link does with its sockets
    def sockets(self) -> list[socket.socket]:
        raise NotImplementedError

    def read(self, sock: socket.socket, max_datagrams: int = 64, max_frames: int = 1 << 30) -> list:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def _log(self, frame: bytes) -> None:
        if self.tlog is not None and frame:
            kept = loggable(frame)
            if kept:
                self.tlog.write(kept)

    def parse(self, data: bytes, mav=None) -> list:
        """Messages of one datagram (UDP: parsed from a clean state) or stream chunk (TCP) that
        the signing rules admit."""
        return self._parse(data, mav)[0]

    def _parse(self, data: bytes, mav=None) -> tuple[list, int]:
        """(admitted messages, how many well-formed ones the signing rules refused)."""
        if mav is None:
            msgs = parse_datagram(self._rx, data)
        else:
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed frames even when robust
                mav.buf, mav.buf_index = bytearray(), 0
                self.bad_frames += 1
                return [], 0
        good, refused = [], 0
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
            elif self.signing is not None and not self.signing.admit(m, self.secure):
                refused += 1
            else:
                good.append(m)
                self._log(m.get_msgbuf())
        self.received += len(good)
        self.refused += refused
        return good, refused

    def _read_datagrams(self, sock, max_datagrams: int, max_frames: int, on_sender=None) -> list:
        """Datagrams waiting on a UDP socket, parsed one by one, until ``max_datagrams`` of them or
        ``max_frames`` parsed frames (the last datagram may add up to MAX_FRAMES_PER_DATAGRAM more)."""
        out: list = []
        for _ in range(max_datagrams):
            if len(out) >= max_frames:
                return out
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:  # EAGAIN: drained; ECONNREFUSED: an ICMP echo of an earlier send
                return out
            msgs, refused = self._parse(data)
            if (msgs or refused) and on_sender is not None:
                on_sender(addr, bool(msgs))
            for m in msgs:
                m.sender_address = addr  # two ground stations on one link are two senders
            out += msgs
        return out

    def stats(self) -> dict:
        return {
            "received": self.received,
            "sent": self.sent,
            "bad_frames": self.bad_frames,
            "refused": self.refused,
            "secure": self.secure,
        }

    def listening(self) -> str | None:
        """The bound ``scheme:host:port`` of a listening link (port 0 resolved), else None."""
        return None

    def close(self) -> None:
        for s in self.sockets():
            s.close()


class UdpOutLink(Link):
    """Sends to a fixed address (a GCS listening there); takes datagrams from that address only."""

    def __init__(self, url: str, host: str, port: int, tlog=None, system_id: int = VEHICLE_SYSTEM_ID, **kw):
        super().__init__(url, tlog, system_id, **kw)
        self.dest = (host, port)
        self.sock = connected_udp(host, port, LinkError, url)

    def sockets(self):
        return [self.sock]

    def read(self, sock, max_datagrams: int = 64, max_frames: int = 1 << 30) -> list:
        return self._read_datagrams(sock, max_datagrams, max_frames)

    def send(self, data: bytes) -> None:
        self._log(data)
        try:
            self.sock.send(data)
            self.sent += 1
        except OSError:
            pass  # nobody listening yet (ECONNREFUSED from an earlier send): UDP semantics


class UdpInLink(Link):
    """Listens; answers every peer heard from in the last 30 s (at most 8).

    A peer is a sender of MAVLink frames; one whose frames were admitted (signed with
    the key, when signing is on) is trusted, and only a trusted peer can push
    another trusted one out of the table: a flood from many ports of frames the
    vehicle refuses cannot cut its ground station off the telemetry.
    """

    def __init__(self, url: str, host: str, port: int, tlog=None, system_id: int = VEHICLE_SYSTEM_ID, **kw):
        super().__init__(url, tlog, system_id, **kw)
        self.sock = bound_udp(host, port, LinkError, url)
        self.peers: dict[tuple, float] = {}  # address -> when last heard
        self.trusted: set[tuple] = set()

    def listening(self) -> str:
        host, port = self.sock.getsockname()
        return f"udpin:{host}:{port}"

    def sockets(self):
        return [self.sock]

    def read(self, sock, max_datagrams: int = 64, max_frames: int = 1 << 30) -> list:
        return self._read_datagrams(sock, max_datagrams, max_frames, self._heard)

    def _heard(self, addr, admitted: bool = True) -> None:
        if addr not in self.peers and len(self.peers) >= _MAX_UDP_PEERS:
            untrusted = [a for a in self.peers if a not in self.trusted]
            if not untrusted and not admitted:
                return
            oldest = min(untrusted or self.peers, key=self.peers.__getitem__)
            del self.peers[oldest]
            self.trusted.discard(oldest)
        self.peers[addr] = time.monotonic()
        if admitted:
            self.trusted.add(addr)

    def send(self, data: bytes) -> None:
        self._log(data)
        now = time.monotonic()
        for addr, seen in list(self.peers.items()):
            if now - seen > _PEER_TTL_S:
                del self.peers[addr]
                self.trusted.discard(addr)
                continue
            try:
                self.sock.sendto(data, addr)
                self.sent += 1
            except OSError:
                pass


class TcpInLink(Link):
    """Listens for TCP clients; each connection gets its own stream parser."""

    def __init__(self, url: str, host: str, port: int, tlog=None, system_id: int = VEHICLE_SYSTEM_ID, **kw):
        super().__init__(url, tlog, system_id, **kw)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
        except OSError as exc:
            self.listener.close()
            raise LinkError(f"cannot listen on {url}: {exc.strerror}") from None
        self.listener.listen(4)
        self.listener.setblocking(False)
        self.conns: dict[socket.socket, object] = {}

    def listening(self) -> str:
        host, port = self.listener.getsockname()
        return f"tcpin:{host}:{port}"

    def sockets(self):
        return [self.listener, *self.conns]

    def read(self, sock, max_datagrams: int = 64, max_frames: int = 1 << 30) -> list:
        if sock is self.listener:
            try:
                conn, addr = sock.accept()
            except OSError:
                return []
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conns[conn] = new_mavlink(self.system_id, VEHICLE_COMPONENT_ID)
            log.info("%s: client %s:%d connected", self.url, *addr)
            return []
        try:
            data = sock.recv(_TCP_READ_BYTES)
        except BlockingIOError:
            return []
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return []
        msgs = self.parse(data, self.conns[sock])
        for m in msgs:
            m.sender_address = ("tcp", sock.fileno())  # one sender per connection
        return msgs

    def _drop(self, conn) -> None:
        self.conns.pop(conn, None)
        conn.close()

    def send(self, data: bytes) -> None:
        self._log(data)
        for conn in list(self.conns):
            try:
                conn.sendall(data)
                self.sent += 1
            except OSError:
                self._drop(conn)


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def open_link(
    url: str,
    tlog: TelemetryLog | None = None,
    system_id: int = VEHICLE_SYSTEM_ID,
    *,
    signing: Signing | None = None,
    link_id: int = 0,
    secure: bool = False,
) -> Link:
    """A GCS link. A secure one (SETUP_SIGNING and unsigned frames accepted) must be on loopback:
    only processes on this machine reach it."""
    scheme, host, port = parse_endpoint(url, ("udpout", "udpin", "tcpin"), LinkError, "a GCS link")
    if secure and not is_loopback(host):
        raise LinkError(f"a secure GCS link must be on loopback (127.0.0.1), got {url!r}")
    if not 0 <= link_id <= 255:
        raise LinkError("at most 256 GCS links (a signature's link id is one byte)")
    cls = {"udpout": UdpOutLink, "udpin": UdpInLink, "tcpin": TcpInLink}[scheme]
    return cls(url, host, port, tlog, system_id, signing=signing, link_id=link_id, secure=secure)
