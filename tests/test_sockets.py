"""Closed sockets: a udpout link hears only its ground station; every socket binds what its URL names."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.gcs.links import open_link

HEARTBEAT = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, 8, 0, 0, 4, 3)


def _udp(host: str = "127.0.0.1") -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    return s


def _read(link, wait_s: float = 0.1) -> list:
    time.sleep(wait_s)
    return link.read(link.sockets()[0])


def test_a_udpout_link_takes_datagrams_from_its_ground_station_only():
    with _udp() as gcs, _udp() as stranger:
        link = open_link(f"udpout:127.0.0.1:{gcs.getsockname()[1]}")
        try:
            assert link.sock.getsockname()[0] == "127.0.0.1"
            address = link.sock.getsockname()
            frame = HEARTBEAT.pack(M.MAVLink(None, 255, 190))
            stranger.sendto(frame, address)
            assert _read(link) == [], "a datagram from another port reached the vehicle"
            gcs.sendto(frame, address)
            assert [m.get_type() for m in _read(link)] == ["HEARTBEAT"]
            link.send_msg(HEARTBEAT)
            assert gcs.recv(300)[:1] == b"\xfd"
        finally:
            link.close()


def test_a_udpout_link_without_a_listener_keeps_working():
    with _udp() as gone:
        port = gone.getsockname()[1]
    link = open_link(f"udpout:127.0.0.1:{port}")
    try:
        for _ in range(5):  # ECONNREFUSED from the ICMP of the last send: never raised
            link.send_msg(HEARTBEAT)
            _read(link, 0.01)
    finally:
        link.close()


def _route_exists(host: str) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect((host, 9))
            return True
        except OSError:
            return False


def test_a_udpout_link_to_another_host_binds_one_interface_not_all():
    host = "192.0.2.1"  # TEST-NET-1: never answers, but needs a route to connect to
    if not _route_exists(host):
        pytest.skip("no route off this machine")
    link = open_link(f"udpout:{host}:14550")
    try:
        assert link.sock.getsockname()[0] not in ("0.0.0.0", "127.0.0.1")
    finally:
        link.close()


@pytest.mark.parametrize("url", ["udpin:127.0.0.1:0", "tcpin:127.0.0.1:0"])
def test_listening_links_bind_the_host_of_their_url(url):
    link = open_link(url)
    try:
        assert link.listening().split(":")[1] == "127.0.0.1"
    finally:
        link.close()


def _inodes(pid: int) -> set[str]:
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


def _sockets_of(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, local address, port) of every IPv4/IPv6 socket the process holds."""
    inodes = _inodes(pid)
    found = []
    for proto in ("udp", "tcp", "udp6", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] not in inodes:
                continue
            addr, port = cols[1].split(":")
            if len(addr) == 8:
                host = socket.inet_ntoa(bytes.fromhex(addr)[::-1])
            else:
                host = socket.inet_ntop(
                    socket.AF_INET6, b"".join(bytes.fromhex(addr[i : i + 8])[::-1] for i in range(0, 32, 8))
                )
            if proto.startswith("tcp") and cols[3] != "0A":
                continue  # only listening TCP sockets; connections are the peer's business
            found.append((proto, host, int(port, 16)))
    return found


@pytest.mark.process
@pytest.mark.skipif(not Path("/proc/self/net/udp").exists(), reason="needs Linux /proc")
def test_every_socket_of_the_vehicle_is_on_loopback(sitl):
    """With loopback URLs (udpout and udpin GCS links, the sim link, zenoh): nothing binds every interface."""
    s = sitl("--gcs", "udpin:127.0.0.1:0", "--gcs", "tcpin:127.0.0.1:0")
    found = _sockets_of(s.autopilot.proc.pid)
    assert len(found) >= 5, found  # sim link, two udp GCS links, tcpin, zenoh
    assert all(host in ("127.0.0.1", "::1") for _, host, _ in found), found
