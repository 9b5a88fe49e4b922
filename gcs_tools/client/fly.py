"""Fly a mission from a ground station: upload, AUTO, arm, wait for every item, summarize."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as M

from morph_core.mission_item import RELATIVE_ALT_FRAMES, MissionItem

from .gcs_client import GcsClient, GcsError

NAV_ITEMS = {M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_DO_CHANGE_SPEED}


@dataclass
class FlightSummary:
    reached: list[dict] = field(default_factory=list)    # seq, command, sim_time_s, wall_time_s
    missing: list[int] = field(default_factory=list)
    final: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"reached": self.reached, "missing": self.missing, "final": self.final}


def final_targets(items: list[MissionItem], home_alt_m: float) -> tuple[float | None, float | None]:
    """The airspeed and altitude the mission ends on (None where it sets none)."""
    v = h = None
    for it in items[1:]:
        if it.command == M.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0:
            v = it.param2
        elif it.command == M.MAV_CMD_NAV_WAYPOINT:
            h = it.z + (home_alt_m if it.frame in RELATIVE_ALT_FRAMES else 0.0)
    return v, h


def fly_mission(g: GcsClient, items: list[MissionItem], timeout_s: float = 600.0, log=print) -> FlightSummary:
    g.mission_upload(items)
    log(f"uploaded {len(items)} items")
    g.reached.clear()
    g.set_mode("AUTO")
    g.arm()
    log("armed in AUTO")
    home = g.recv("HOME_POSITION", 5.0)
    if home is None and g.command(M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_ACCEPTED:
        home = g.recv("HOME_POSITION", 3.0)
    if home is None:
        raise GcsError("no HOME_POSITION from the vehicle")
    home_alt = home.altitude / 1000.0
    expected = [it.seq for it in items[1:] if it.command in NAV_ITEMS]
    summary = FlightSummary()
    wall0 = time.monotonic()
    deadline = wall0 + timeout_s
    seen: set[int] = set()
    cursor = 0
    while set(expected) - seen and time.monotonic() < deadline:
        if cursor >= len(g.reached) or g.reached[cursor][1] is None:
            g.recv(("MISSION_ITEM_REACHED", "SYSTEM_TIME"), 1.0)
            continue
        seq, sim_t = g.reached[cursor]
        cursor += 1
        if seq in seen:
            continue
        seen.add(seq)
        cmd = next((it.command for it in items if it.seq == seq), -1)
        name = M.enums["MAV_CMD"][cmd].name.replace("MAV_CMD_", "") if cmd in M.enums["MAV_CMD"] else str(cmd)
        summary.reached.append({"seq": seq, "command": name, "sim_time_s": sim_t,
                                "wall_time_s": time.monotonic() - wall0})
        log(f"reached item {seq} ({name}) at t = {sim_t:.1f} s simulated")
    summary.missing = sorted(set(expected) - seen)
    hud = g.recv("VFR_HUD", 3.0)
    v_target, h_target = final_targets(items, home_alt)
    summary.final = {"airspeed_m_s": hud.airspeed, "alt_m": hud.alt,
                     "airspeed_target_m_s": v_target, "alt_target_m": h_target,
                     "airspeed_error_m_s": None if v_target is None else hud.airspeed - v_target,
                     "alt_error_m": None if h_target is None else hud.alt - h_target}
    return summary
