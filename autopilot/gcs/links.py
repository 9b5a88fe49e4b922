"""GCS transports: ``udpout:``, ``udpin:`` and ``tcpin:`` links, each with its own parser.

Every link keeps its own MAVLink codec (sequence numbers are per link) and
reports the frames it received; the vehicle loop selects on all of them.
"""
from __future__ import annotations

import logging
import socket
import struct
import time
from typing import BinaryIO

from morph_core.endpoints import bound_udp, client_udp, parse_endpoint
from morph_core.errors import MorphError
from morph_core.simlink import new_mavlink, parse_datagram, sanitized

log = logging.getLogger("autopilot.gcs")

VEHICLE_SYSTEM_ID = 1          # the default; --sysid sets another
VEHICLE_COMPONENT_ID = 1
_MAX_UDP_PEERS = 8
_PEER_TTL_S = 30.0
_TCP_READ_BYTES = 2048     # per connection and turn: bounds the frames one read can hold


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
    """One GCS endpoint. ``sockets()`` for select, ``read(sock)`` for frames, ``send(data)``."""

    def __init__(self, url: str, tlog: TelemetryLog | None = None, system_id: int = VEHICLE_SYSTEM_ID):
        self.url = url
        self.tlog = tlog
        self.system_id = system_id
        self.mav = new_mavlink(system_id, VEHICLE_COMPONENT_ID)
        self.last_heartbeat_s: float | None = None
        self.bad_frames = 0
        self.received = 0
        self.sent = 0

    def pack(self, msg) -> bytes:
        try:
            data = msg.pack(self.mav)
        except struct.error:     # a float beyond float32 (an absurd state): send it as +-inf
            data = sanitized(msg).pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send_msg(self, msg) -> None:
        self.send(self.pack(msg))

    def _log(self, data: bytes) -> None:
        if self.tlog is not None and data:
            self.tlog.write(data)

    def parse(self, data: bytes, mav=None) -> list:
        """Messages of one datagram (UDP: parsed from a clean state) or stream chunk (TCP)."""
        self._log(data)
        if mav is None:
            msgs = parse_datagram(self.mav, data)
        else:
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:   # pymavlink raises on some malformed frames even when robust
                mav.buf, mav.buf_index = bytearray(), 0
                self.bad_frames += 1
                return []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
            else:
                good.append(m)
        self.received += len(good)
        return good

    def _read_datagrams(self, sock, max_datagrams: int, max_frames: int, on_sender=None) -> list:
        """Datagrams waiting on a UDP socket, parsed one by one, until ``max_datagrams`` of them or
        ``max_frames`` parsed frames (the last datagram may add up to MAX_FRAMES_PER_DATAGRAM more)."""
        out = []
        for _ in range(max_datagrams):
            if len(out) >= max_frames:
                return out
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:   # EAGAIN: drained; ECONNREFUSED: an ICMP echo of an earlier send
                return out
            if on_sender is not None:
                on_sender(addr)
            out += self.parse(data)
        return out

    def stats(self) -> dict:
        return {"received": self.received, "sent": self.sent, "bad_frames": self.bad_frames}

    def listening(self) -> str | None:
        """The bound ``scheme:host:port`` of a listening link (port 0 resolved), else None."""
        return None

    def close(self) -> None:
        for s in self.sockets():
            s.close()


class UdpOutLink(Link):
    """Sends to a fixed address (a GCS listening there); takes replies from it."""

    def __init__(self, url: str, host: str, port: int, tlog=None, system_id: int = VEHICLE_SYSTEM_ID):
        super().__init__(url, tlog, system_id)
        self.dest = (host, port)
        self.sock = client_udp(host)

    def sockets(self):
        return [self.sock]

    def read(self, sock, max_datagrams: int = 64, max_frames: int = 1 << 30) -> list:
        return self._read_datagrams(sock, max_datagrams, max_frames)

    def send(self, data: bytes) -> None:
        self._log(data)
        try:
            self.sock.sendto(data, self.dest)
            self.sent += 1
        except OSError:
            pass   # nobody listening yet: UDP semantics


class UdpInLink(Link):
    """Listens; answers every peer heard from in the last 30 s."""

    def __init__(self, url: str, host: str, port: int, tlog=None, system_id: int = VEHICLE_SYSTEM_ID):
        super().__init__(url, tlog, system_id)
        self.sock = bound_udp(host, port, LinkError, url)
        self.peers: dict[tuple, float] = {}

    def listening(self) -> str:
        host, port = self.sock.getsockname()
        return f"udpin:{host}:{port}"

    def sockets(self):
        return [self.sock]

    def read(self, sock, max_datagrams: int = 64, max_frames: int = 1 << 30) -> list:
        return self._read_datagrams(sock, max_datagrams, max_frames, self._heard)

    def _heard(self, addr) -> None:
        if addr not in self.peers and len(self.peers) >= _MAX_UDP_PEERS:
            oldest = min(self.peers, key=self.peers.get)
            del self.peers[oldest]
        self.peers[addr] = time.monotonic()

    def send(self, data: bytes) -> None:
        self._log(data)
        now = time.monotonic()
        for addr, seen in list(self.peers.items()):
            if now - seen > _PEER_TTL_S:
                del self.peers[addr]
                continue
            try:
                self.sock.sendto(data, addr)
                self.sent += 1
            except OSError:
                pass


class TcpInLink(Link):
    """Listens for TCP clients; each connection gets its own stream parser."""

    def __init__(self, url: str, host: str, port: int, tlog=None, system_id: int = VEHICLE_SYSTEM_ID):
        super().__init__(url, tlog, system_id)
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
        return self.parse(data, self.conns[sock])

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


def open_link(url: str, tlog: TelemetryLog | None = None, system_id: int = VEHICLE_SYSTEM_ID) -> Link:
    scheme, host, port = parse_endpoint(url, ("udpout", "udpin", "tcpin"), LinkError, "a GCS link")
    cls = {"udpout": UdpOutLink, "udpin": UdpInLink, "tcpin": TcpInLink}[scheme]
    return cls(url, host, port, tlog, system_id)
