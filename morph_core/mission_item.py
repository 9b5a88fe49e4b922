"""A mission item as stored and exchanged: the fields of MISSION_ITEM_INT, in wire units.

Kept wire-shaped on purpose (x, y in degE7 for global frames) so an upload
downloads bit-identical; :mod:`autopilot.mission` interprets items in SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .wire_units import deg_to_e7, e7_to_deg

# Frames whose x/y are latitude/longitude and whose z is an altitude.
GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
RELATIVE_ALT_FRAMES = {mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


@dataclass(frozen=True)
class MissionItem:
    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0  # latitude degE7 in global frames, else param5 as sent
    y: int = 0  # longitude degE7 in global frames, else param6 as sent
    z: float = 0.0  # altitude (m) or param7
    mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION

    @property
    def lat_deg(self) -> float:
        return e7_to_deg(self.x)

    @property
    def lon_deg(self) -> float:
        return e7_to_deg(self.y)

    def renumbered(self, seq: int) -> MissionItem:
        return replace(self, seq=seq)

    @classmethod
    def from_item_int(cls, msg) -> MissionItem:
        """From a MISSION_ITEM_INT (the wire's integer x/y as they are; the mission type left as the default)."""
        return cls(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.x,
            msg.y,
            msg.z,
        )

    def to_message(self, target_system: int, target_component: int, legacy: bool = False):
        """The MISSION_ITEM_INT (``legacy``: the float MISSION_ITEM, x/y in degrees in global frames) that
        sends this item to (target_system, target_component), as a mission of MAV_MISSION_TYPE_MISSION."""
        fields = (self.seq, self.frame, self.command, self.current, self.autocontinue)
        params = (self.param1, self.param2, self.param3, self.param4)
        mission = mavlink.MAV_MISSION_TYPE_MISSION
        if legacy:
            x, y = self.float_position()
            return mavlink.MAVLink_mission_item_message(
                target_system, target_component, *fields, *params, x, y, self.z, mission
            )
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, *fields, *params, self.x, self.y, self.z, mission
        )

    @classmethod
    def from_float_position(
        cls, seq: int, frame: int, command: int, params4, lat_or_x: float, lon_or_y: float, z: float, **kw
    ) -> MissionItem:
        """From the float x/y of MISSION_ITEM or a mission file: degrees in global frames.

        Raises ValueError for a non-finite x or y (there is no integer to store)."""
        for name, v in (("x (latitude)", lat_or_x), ("y (longitude)", lon_or_y)):
            if not math.isfinite(v):
                raise ValueError(f"mission item {seq}: {name} is {v}")
        if frame in GLOBAL_FRAMES:
            x, y = deg_to_e7(lat_or_x), deg_to_e7(lon_or_y)
        else:
            x, y = round(lat_or_x), round(lon_or_y)
        p = [0.0 if v is None else float(v) for v in params4]
        return cls(seq, frame, command, param1=p[0], param2=p[1], param3=p[2], param4=p[3], x=x, y=y, z=float(z), **kw)

    def float_position(self) -> tuple[float, float]:
        """x/y as MISSION_ITEM (float) carries them: degrees in global frames."""
        if self.frame in GLOBAL_FRAMES:
            return e7_to_deg(self.x), e7_to_deg(self.y)
        return float(self.x), float(self.y)
