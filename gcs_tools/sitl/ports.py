"""Ports of several vehicles on one machine: instance N adds N to every port, and flies as system N + 1.

The defaults (sim link 14560, GCS outputs 14550 and 14540, zenoh 7447) are
ten apart, so an offset of one per instance (as PX4's multi-vehicle SITL
does for its 14540 + N MAVSDK port) keeps ten instances, 0..9, apart:

    instance N: sim link 14560 + N, GCS udpout 14550 + N and 14540 + N,
                zenoh tcp/127.0.0.1:7447 + N, MAVLink system id N + 1

(ArduPilot's ``-I N`` adds 10 * N to its own ports; the same with ours would
land instance 1's GCS output on instance 0's sim link). A port given as 0
stays 0 (each vehicle gets its own free port); a port given explicitly is
offset by the same rule, so ``--gcs udpin:0.0.0.0:14600 --count 3`` listens on
14600, 14601 and 14602.
"""

from __future__ import annotations

from dataclasses import dataclass

from morph_core.errors import MorphError

SIM_PORT = 14560
GCS_OUTPUTS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")  # QGC/MAVProxy, MAVSDK/scripts
ZENOH_LISTEN = "tcp/127.0.0.1:7447"
MAX_INSTANCE = 9


class InstanceError(MorphError):
    """An instance number or count outside what the port rule keeps apart."""


def offset_port(url: str, offset: int, sep: str = ":") -> str:
    """``url`` with ``offset`` added to its port (the text after the last ``:``); port 0 stays 0."""
    head, _, port = url.rpartition(":")
    tail = ""
    for mark in ("?", "#"):
        if mark in port:
            port, rest = port.split(mark, 1)
            tail = mark + rest
    if not port.isdigit() or int(port) == 0 or offset == 0:
        return url
    new = int(port) + offset
    if new > 65535:
        raise InstanceError(f"{url} offset by {offset} is beyond port 65535")
    return f"{head}:{new}{tail}"


@dataclass(frozen=True)
class VehiclePorts:
    """Where one vehicle of a SITL talks."""

    instance: int
    sysid: int
    sim_port: int
    gcs: tuple[str, ...]  # autopilot --gcs URLs (the defaults included, when kept)
    zenoh_listen: str
    scripts_output: str | None = None  # the default 14540 + N output, when kept
    secure_gcs: tuple[str, ...] = ()  # autopilot --secure-gcs URLs


def client_url(links: list[tuple[str, str | None]], scripts_output: str | None) -> str | None:
    """How a ground-station client reaches a started autopilot, from its (url, listening endpoint) links.

    A listening link first (any number of clients may send to it), else the
    scripts' default output (14540 + N), else the last loopback udpout link.
    """
    for _, listening in links:
        if listening and listening.startswith("udpin:"):
            host, _, port = listening[len("udpin:") :].rpartition(":")
            return f"udpout:{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{port}"
    urls = [u for u, _ in links]
    if scripts_output in urls:
        return "udpin:" + scripts_output[len("udpout:") :]
    loopback = [u for u in urls if u.startswith("udpout:127.")]
    return "udpin:" + loopback[-1][len("udpout:") :] if loopback else None


def fleet_ports(
    *,
    count: int = 1,
    instance: int = 0,
    sim_port: int = SIM_PORT,
    gcs: tuple[str, ...] = (),
    default_gcs: bool = True,
    zenoh_listen: str = ZENOH_LISTEN,
    sysid: int | None = None,
    secure_gcs: tuple[str, ...] = (),
) -> list[VehiclePorts]:
    """The ports of ``count`` vehicles from ``instance`` on: vehicle k is instance ``instance + k``."""
    if count < 1:
        raise InstanceError(f"--count must be 1 or more, got {count}")
    if not 0 <= instance <= MAX_INSTANCE or instance + count - 1 > MAX_INSTANCE:
        raise InstanceError(
            f"instances {instance}..{instance + count - 1} do not fit the port rule "
            f"(instance N adds N to every port; 0..{MAX_INSTANCE} stay apart); for more "
            "vehicles give free ports: --sim-port 0 --zenoh-listen tcp/127.0.0.1:0 "
            "--no-default-gcs --gcs udpin:127.0.0.1:0"
        )
    first_sysid = instance + 1 if sysid is None else sysid
    if first_sysid + count - 1 > 255:
        raise InstanceError(f"system ids {first_sysid}..{first_sysid + count - 1} go beyond 255")
    out = []
    for k in range(count):
        n = instance + k
        links = tuple(offset_port(u, n) for u in ((GCS_OUTPUTS if default_gcs else ()) + tuple(gcs)))
        out.append(
            VehiclePorts(
                instance=n,
                sysid=first_sysid + k,
                sim_port=0 if sim_port == 0 else sim_port + n,
                gcs=links,
                zenoh_listen=offset_port(zenoh_listen, n),
                scripts_output=offset_port(GCS_OUTPUTS[1], n) if default_gcs else None,
                secure_gcs=tuple(offset_port(u, n) for u in secure_gcs),
            )
        )
    return out
