"""The mission microservice: upload (with retries), download, clear, set current.

Only MAV_MISSION_TYPE_MISSION is stored; fence and rally lists are empty
(downloads return 0 items, uploads are refused as unsupported).
An upload is staged and swapped in whole when complete, so a failed or
abandoned upload leaves the stored mission as it was.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.mission_item import GLOBAL_FRAMES, MissionItem

from ..mission import MAX_ITEMS, MissionStore

log = logging.getLogger("autopilot.mission")
M = mavlink
MISSION = M.MAV_MISSION_TYPE_MISSION
ITEM_TIMEOUT_S = 1.5     # the mission protocol's default retry timeout
# Re-requests of one item before the upload is abandoned. On a link that loses 20 % each way an
# exchange fails 36 % of the time: 5 retries abandon ~0.2 % of items, 10 retries ~1e-5.
MAX_RETRIES = 10
_VALID_FRAMES = {v for v, e in M.enums["MAV_FRAME"].items() if not e.name.endswith(("_ENUM_END",)) and "RESERVED" not in e.name}
_INT32_MAX = 2**31 - 1      # MISSION_ITEM_INT.x/y: an item must download as it came


@dataclass
class Upload:
    link: object
    sysid: int
    compid: int
    count: int
    items: list
    next_seq: int = 0
    deadline: float = 0.0
    retries: int = 0


class MissionService:
    def __init__(self, store: MissionStore, vehicle, outbox, clock):
        self.store = store
        self.vehicle = vehicle
        self.out = outbox
        self.clock = clock
        self.upload: Upload | None = None
        self._completed: tuple | None = None   # (link, sysid, count) of the last upload, to re-ACK

    def handle(self, link, msg) -> bool:
        kind = msg.get_type()
        handler = {
            "MISSION_COUNT": self._count, "MISSION_ITEM_INT": self._item, "MISSION_ITEM": self._item,
            "MISSION_REQUEST_LIST": self._request_list, "MISSION_REQUEST_INT": self._request,
            "MISSION_REQUEST": self._request, "MISSION_CLEAR_ALL": self._clear,
            "MISSION_SET_CURRENT": self._set_current, "MISSION_ACK": lambda link, msg: None,
        }.get(kind)
        if handler is None:
            return False
        handler(link, msg)
        return True

    # --- helpers ----------------------------------------------------------
    def _ack(self, link, msg_or_up, result: int, mission_type: int = MISSION) -> None:
        sysid, compid = (msg_or_up.sysid, msg_or_up.compid) if isinstance(msg_or_up, Upload) else (
            msg_or_up.get_srcSystem(), msg_or_up.get_srcComponent())
        self.out.reply(link, M.MAVLink_mission_ack_message(sysid, compid, result, mission_type))

    def _request_item(self) -> None:
        up = self.upload
        self.out.reply(up.link, M.MAVLink_mission_request_int_message(up.sysid, up.compid, up.next_seq, MISSION))
        up.deadline = self.clock() + ITEM_TIMEOUT_S

    def tick(self, now: float) -> None:
        """Retry or abandon a stalled upload."""
        up = self.upload
        if up is None or now < up.deadline:
            return
        if up.retries >= MAX_RETRIES:
            self.upload = None
            self.out.statustext(M.MAV_SEVERITY_WARNING, "Mission upload timed out: mission unchanged", up.link)
            self._ack(up.link, up, M.MAV_MISSION_OPERATION_CANCELLED)
            return
        up.retries += 1
        self._request_item()

    # --- upload -------------------------------------------------------------
    def _count(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        if mtype != MISSION:
            self._ack(link, msg, M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if self.upload is not None and self.upload.link is not link:
            self._ack(link, msg, M.MAV_MISSION_DENIED)
            return
        if msg.count > MAX_ITEMS:
            self._ack(link, msg, M.MAV_MISSION_NO_SPACE)
            self.out.statustext(M.MAV_SEVERITY_WARNING, f"Mission of {msg.count} items refused (max {MAX_ITEMS})", link)
            return
        if msg.count == 0:
            self._commit(link, msg.get_srcSystem(), [])
            self._ack(link, msg, M.MAV_MISSION_ACCEPTED)
            return
        self.upload = Upload(link, msg.get_srcSystem(), msg.get_srcComponent(), msg.count, [None] * msg.count)
        self._completed = None
        self._request_item()

    def _item(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        up = self.upload
        if up is None or up.link is not link or mtype != MISSION:
            done = self._completed
            if done and done[0] is link and msg.seq == done[2] - 1:
                self._ack(link, msg, M.MAV_MISSION_ACCEPTED)   # our ACK was lost: say it again
            return
        if msg.seq != up.next_seq:
            self._request_item()        # duplicate or out of order: ask for what we need
            return
        try:
            item = self._to_item(msg)
        except (ValueError, OverflowError):   # a legacy item with a NaN or infinite x/y
            item = None
        error = M.MAV_MISSION_INVALID_PARAM5_X if item is None else self._validate(item)
        if error is not None:
            self.upload = None
            self._ack(link, up, error)
            self.out.statustext(M.MAV_SEVERITY_WARNING, f"Mission item {msg.seq} invalid: mission unchanged", link)
            return
        up.items[up.next_seq] = item
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_item()
            return
        self.upload = None
        self._commit(link, up.sysid, up.items)
        self._completed = (link, up.sysid, up.count)
        self._ack(link, up, M.MAV_MISSION_ACCEPTED)

    @staticmethod
    def _to_item(msg) -> MissionItem:
        if msg.get_type() == "MISSION_ITEM":   # legacy: float lat/lon in degrees
            return MissionItem.from_float_position(
                msg.seq, msg.frame, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4),
                msg.x, msg.y, msg.z, current=msg.current, autocontinue=msg.autocontinue)
        return MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                           msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)

    @staticmethod
    def _validate(item: MissionItem) -> int | None:
        if item.frame not in _VALID_FRAMES:
            return M.MAV_MISSION_UNSUPPORTED_FRAME
        if not math.isfinite(item.z):
            return M.MAV_MISSION_INVALID_PARAM7
        if item.frame in GLOBAL_FRAMES and abs(item.x) > 900000000 or abs(item.x) > _INT32_MAX:
            return M.MAV_MISSION_INVALID_PARAM5_X
        if item.frame in GLOBAL_FRAMES and abs(item.y) > 1800000000 or abs(item.y) > _INT32_MAX:
            return M.MAV_MISSION_INVALID_PARAM6_Y
        return None

    def _commit(self, link, sysid, items) -> None:
        try:
            self.store.replace(items)
        except OSError as exc:
            self.out.statustext(M.MAV_SEVERITY_ERROR, f"Mission not saved: {exc}", link)
            return
        self.vehicle.mission_replaced()
        self.out.statustext(M.MAV_SEVERITY_INFO, f"Mission: {len(items)} items stored", link)

    # --- download / clear / current -----------------------------------------
    def _request_list(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        count = len(self.store.items) if mtype == MISSION else 0
        self.out.reply(link, M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                            count, mtype))

    def _request(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        items = self.store.items if mtype == MISSION else []
        if not 0 <= msg.seq < len(items):
            self._ack(link, msg, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[msg.seq]
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.get_type() == "MISSION_REQUEST":
            x, y = it.float_position()
            out = M.MAVLink_mission_item_message(sysid, compid, it.seq, it.frame, it.command, it.current,
                                                 it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                 x, y, it.z, MISSION)
        else:
            out = M.MAVLink_mission_item_int_message(sysid, compid, it.seq, it.frame, it.command, it.current,
                                                     it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                     it.x, it.y, it.z, MISSION)
        self.out.reply(link, out)

    def _clear(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        if mtype in (MISSION, M.MAV_MISSION_TYPE_ALL):
            self._commit(link, msg.get_srcSystem(), [])
        self._ack(link, msg, M.MAV_MISSION_ACCEPTED, mtype)

    def _set_current(self, link, msg) -> None:
        ok = self.vehicle.set_mission_current(msg.seq)
        if not ok.ok:
            self.out.statustext(M.MAV_SEVERITY_WARNING, ok.reason, link)
        self.out.broadcast(self.out.telemetry.mission_current())

    def reached(self, seq: int) -> None:
        # SYSTEM_TIME right after it carries the simulated time of the event (time_boot_ms).
        self.out.broadcast(M.MAVLink_mission_item_reached_message(seq))
        self.out.broadcast(self.out.telemetry.system_time())
