"""The vehicle loop in process, with links that record what the vehicle sends and a plant step at trim."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.gcs.links import Link
from morph_core.gcs_wire import StatustextAssembler
from morph_core.mission_item import MissionItem
from morph_core.simlink import ActuatorCommand, PlantIdentity, SimState

GCS = M.MAVLink(None, 255, 190)  # frames as a ground station (system 255) sends them


def trim_step(t_us: int, identity: PlantIdentity, alt_m: float = 5000.0, lat_deg: float = 47.4) -> SimState:
    return SimState(
        t_us,
        40.0,
        0.1257,
        0.1257,
        0.0,
        alt_m,
        0.0,
        lat_deg,
        8.5,
        (40.0, 0.0, 0.0),
        (0.0, 0.0, -9.8),
        35.0,
        ActuatorCommand(-0.289, 42.62, 0.2),
        plant=identity,
    )


def small_mission():
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
        MissionItem(1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, z=20.0),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=600.0),
    ]


class RecordingLink(Link):
    """A link without a socket: what the vehicle sends to it is kept in ``sent``."""

    def __init__(self, url: str = "record:"):
        super().__init__(url)
        self.sent: list = []

    def sockets(self):
        return []

    def send_msg(self, msg) -> None:
        self.sent.append(msg)

    def of(self, kind: str) -> list:
        return [m for m in self.sent if m.get_type() == kind]

    def texts(self) -> list[str]:
        """The STATUSTEXTs sent, chunks put back together as a ground station does."""
        asm, rx = StatustextAssembler(), M.MAVLink(None, 255, 190)
        whole = (asm.add(rx.parse_char(m.pack(self.mav))) for m in self.of("STATUSTEXT"))
        return [t for t in whole if t is not None]

    def feed(self, loop, msg) -> None:
        """``msg`` as if a ground station had sent it on this link (through the parser)."""
        for parsed in self.parse(msg.pack(GCS)):
            loop._handle_gcs(self, parsed)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_loop(tmp_path, trims, links):
    """The real loop and services around a fresh vehicle; the sim link points at a port nobody serves."""
    from autopilot.loop import AutopilotLoop
    from autopilot.mission import MissionStore
    from autopilot.params import ParamStore
    from autopilot.vehicle import Vehicle

    vehicle = Vehicle(trims.airframe, ParamStore(tmp_path / "params.json"), MissionStore(tmp_path / "mission.json"))
    return AutopilotLoop(vehicle, links, f"udpout:127.0.0.1:{free_udp_port()}")


def step(loop, t_us: int, identity: PlantIdentity, **kw) -> None:
    loop._control(trim_step(t_us, identity, **kw), time.monotonic(), time.perf_counter())
