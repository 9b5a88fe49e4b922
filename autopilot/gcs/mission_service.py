"""The mission microservice: upload (with retries), download, clear, set current.

Only MAV_MISSION_TYPE_MISSION is stored; fence and rally lists are empty
(downloads return 0 items, uploads are refused as unsupported).
An upload is staged and swapped in whole when complete, so a failed or
abandoned upload leaves the stored mission as it was.

- Targets are checked as each item arrives (:func:`autopilot.mission.item_problem`):
  an item the vehicle would refuse in flight ends the upload with the matching
  MISSION_ACK error (INVALID_PARAM2 for a speed, INVALID_PARAM7 for an altitude),
  its reason sent by STATUSTEXT just before, and the stored mission unchanged.
- The MISSION_ACK of an upload or a clear is sent only once the mission file is
  on disk (the background writer calls back); the new mission is flown from then.
- A mission frame sent before one the vehicle already acted on (a retransmission
  the link delayed) is dropped (:class:`FrameOrder`): a completed upload cannot be
  undone by a stale MISSION_CLEAR_ALL, MISSION_COUNT, item or MISSION_SET_CURRENT.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.mission_item import GLOBAL_FRAMES, MissionItem

from ..mission import MAX_ITEMS, MissionStore, TargetLimits, item_problem

log = logging.getLogger("autopilot.mission")
M = mavlink
MISSION = M.MAV_MISSION_TYPE_MISSION
ITEM_TIMEOUT_S = 1.5  # the mission protocol's default retry timeout
# Re-requests of one item before the upload is abandoned. On a link that loses 20 % each way an
# exchange fails 36 % of the time: 5 retries abandon ~0.2 % of items, 10 retries ~1e-5.
MAX_RETRIES = 10
_VALID_FRAMES = {
    v for v, e in M.enums["MAV_FRAME"].items() if not e.name.endswith(("_ENUM_END",)) and "RESERVED" not in e.name
}
_INT32_MAX = 2**31 - 1  # MISSION_ITEM_INT.x/y: an item must download as it came
# How long a ground station's newest acted-on mission frame is remembered: far longer than a link
# delays a datagram or the protocol's retries last (1.5 s each), far shorter than the 8-bit frame
# counter takes to come round at the few mission frames a second a ground station sends.
STALE_WINDOW_S = 10.0
FRESH_NUMBERS = 16  # a sender that starts again numbers its frames from 0: its first heartbeat is below this
# The messages that change the mission or where it is flown from.
CHANGING = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT")


def _behind(seq: int, newer: int) -> bool:
    """Whether frame number ``seq`` was sent before ``newer`` (MAVLink's 8-bit counter, half a turn)."""
    return 1 <= (newer - seq) % 256 <= 127


class FrameOrder:
    """Which mission frames of a ground station were sent before one the vehicle already acted on.

    MAVLink numbers the frames of each sender (system, component) 0..255 in turn. A mission frame
    numbered behind the newest mission frame acted on from the same sender on the same link was
    sent before it: a retransmission, or a copy the link delayed. Acting on it would undo what
    came after it (a CLEAR_ALL re-sent while its ACK was on the way, landing after the upload that
    followed), so it is stale. The order is followed only for a sender that announces itself with
    heartbeats (every ground station does, at 1 Hz): a heartbeat numbered afresh (behind the record
    and below FRESH_NUMBERS) means the sender started again, which forgets the record; a script
    that sends no heartbeat, whose every run numbers from 0, is never judged. A record lives
    ``window_s``. With signing on, the signature's timestamp refuses such frames first.

    Started again, or delayed: a sender's first frames are all numbered below FRESH_NUMBERS, so a
    heartbeat the link held back behind a mission frame is low and behind the record, as a restart's
    first heartbeat is. Two things tell them apart. A held-back heartbeat is numbered after the last
    heartbeat heard (or is a copy of it) and changes nothing. One numbered behind that too starts a
    new numbering from itself: frames at or after it are the restarted sender's and are not judged,
    frames before it still are. So a copy the link delayed past the next heartbeat exempts only the
    frames numbered between it and the record, not the whole record.
    """

    def __init__(self, clock, window_s: float = STALE_WINDOW_S, beat_s: float = 3.0):
        self.clock, self.window_s, self.beat_s = clock, window_s, beat_s
        # (link, address, sysid, compid) -> (seq, when, the number a restart began at or None)
        self._acted: dict[tuple, tuple[int, float, int | None]] = {}
        # (link, address, sysid, compid) -> when its last heartbeat came, and that heartbeat's number
        self._beat: dict[tuple, tuple[float, int]] = {}

    @staticmethod
    def _key(link, msg) -> tuple:
        # the sender's address too: every process of a ground station on a udpin or tcpin link has its own
        return link, getattr(msg, "sender_address", None), msg.get_srcSystem(), msg.get_srcComponent()

    def stale(self, link, msg) -> bool:
        key = self._key(link, msg)
        record = self._acted.get(key)
        if record is None:
            return False
        if self.clock() - record[1] > self.window_s:
            del self._acted[key]
            return False
        seq, _, restart = record
        if restart is not None and not _behind(msg.get_seq(), restart):
            return False  # numbered afresh by the restarted sender
        return _behind(msg.get_seq(), seq)

    def acted(self, link, msg) -> None:
        key = self._key(link, msg)
        now = self.clock()
        beat = self._beat.get(key)
        if beat is not None and now - beat[0] <= self.beat_s:
            self._acted[key] = (msg.get_seq(), now, None)

    def heartbeat(self, link, msg) -> None:
        key = self._key(link, msg)
        seq = msg.get_seq()
        last = self._beat.get(key)
        self._beat[key] = (self.clock(), seq)
        record = self._acted.get(key)
        # numbered afresh (behind the record, near 0, and behind the heartbeat before it): the sender
        # started again from here. A heartbeat the link held back is behind the record too, but after
        # the last one heard.
        if (
            record is not None
            and seq < FRESH_NUMBERS
            and _behind(seq, record[0])
            and (last is None or _behind(seq, last[1]))
            and (record[2] is None or _behind(seq, record[2]))
        ):
            self._acted[key] = (record[0], record[1], seq)
        if len(self._beat) > 64:  # senders come and go: keep the table small
            oldest = min(self._beat, key=lambda k: self._beat[k][0])
            del self._beat[oldest]
            self._acted.pop(oldest, None)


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
        self._completed: tuple | None = None  # (link, sysid, count) of the last upload, to re-ACK
        self.order = FrameOrder(clock)
        self.stale = 0  # stale mission frames dropped
        self._stale_said: set[str] = set()
        self._run = None  # the mission run (MissionRunner) whose reached items _reached holds
        self._reached: dict[int, list] = {}  # seq -> the messages that announced it

    def handle(self, link, msg) -> bool:
        kind = msg.get_type()
        if kind in CHANGING and self.order.stale(link, msg):
            self._drop_stale(link, kind)
            return True
        handler = {
            "MISSION_COUNT": self._count,
            "MISSION_ITEM_INT": self._item,
            "MISSION_ITEM": self._item,
            "MISSION_REQUEST_LIST": self._request_list,
            "MISSION_REQUEST_INT": self._request,
            "MISSION_REQUEST": self._request,
            "MISSION_CLEAR_ALL": self._clear,
            "MISSION_SET_CURRENT": self._set_current,
            "MISSION_ACK": lambda link, msg: None,
        }.get(kind)
        if handler is None:
            return False
        handler(link, msg)
        return True

    def heartbeat(self, link, msg) -> None:
        """Every heartbeat a ground station sends: how a restarted one is told from a stale frame."""
        self.order.heartbeat(link, msg)

    def stats(self) -> dict:
        return {"stale_frames_dropped": self.stale}

    def _drop_stale(self, link, kind: str) -> None:
        self.stale += 1
        if kind not in self._stale_said:  # said once per kind; counted always
            self._stale_said.add(kind)
            self.out.statustext(
                M.MAV_SEVERITY_WARNING, f"stale {kind} dropped: sent before a mission frame already acted on", link
            )

    # --- helpers ----------------------------------------------------------
    def _ack(self, link, msg_or_up, result: int, mission_type: int = MISSION) -> None:
        sysid, compid = (
            (msg_or_up.sysid, msg_or_up.compid)
            if isinstance(msg_or_up, Upload)
            else (msg_or_up.get_srcSystem(), msg_or_up.get_srcComponent())
        )
        self.out.reply(link, M.MAVLink_mission_ack_message(sysid, compid, result, mission_type))

    def _request_item(self) -> None:
        up = self.upload
        assert up is not None  # called with an upload under way
        self.out.reply(up.link, M.MAVLink_mission_request_int_message(up.sysid, up.compid, up.next_seq, MISSION))
        up.deadline = self.clock() + ITEM_TIMEOUT_S

    def tick(self, now: float) -> None:
        """Acknowledge what reached the disk; retry or abandon a stalled upload."""
        writer = self.store.writer
        if writer is not None:
            writer.deliver()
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
        self.order.acted(link, msg)
        if msg.count == 0:
            self._commit(link, msg, [])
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
                self._ack(link, msg, M.MAV_MISSION_ACCEPTED)  # our ACK was lost: say it again
            return
        if msg.seq != up.next_seq:
            self._request_item()  # duplicate or out of order: ask for what we need
            return
        try:
            item = self._to_item(msg)
        except (ValueError, OverflowError):  # a legacy item with a NaN or infinite x/y
            item = None
        error = (M.MAV_MISSION_INVALID_PARAM5_X, "position not finite") if item is None else self._validate(item)
        if error is not None:
            self.upload = None
            # the reason first: a ground station shows it beside the MISSION_ACK error that follows
            self.out.statustext(
                M.MAV_SEVERITY_WARNING, f"Mission item {msg.seq} refused: {error[1]}: mission unchanged", link
            )
            self._ack(link, up, error[0])
            return
        self.order.acted(link, msg)
        up.items[up.next_seq] = item
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_item()
            return
        self.upload = None
        self._commit(link, up, up.items, completed=(link, up.sysid, up.count))

    @staticmethod
    def _to_item(msg) -> MissionItem:
        if msg.get_type() == "MISSION_ITEM":  # legacy: float lat/lon in degrees
            return MissionItem.from_float_position(
                msg.seq,
                msg.frame,
                msg.command,
                (msg.param1, msg.param2, msg.param3, msg.param4),
                msg.x,
                msg.y,
                msg.z,
                current=msg.current,
                autocontinue=msg.autocontinue,
            )
        return MissionItem.from_item_int(msg)

    def _home_alt_m(self) -> float | None:
        """Where relative altitudes count from: home, or before arming (which sets home) where the vehicle is."""
        v = self.vehicle
        if v.home is not None:
            return v.home.alt_m
        return v.state.alt_m if v.state is not None else None

    def _validate(self, item: MissionItem) -> tuple[int, str] | None:
        """(MAV_MISSION_RESULT, reason) if the item cannot be stored or flown, else None."""
        if item.frame not in _VALID_FRAMES:
            return M.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {item.frame} unknown"
        if not math.isfinite(item.z):
            return M.MAV_MISSION_INVALID_PARAM7, "z (param7) not finite"
        if item.frame in GLOBAL_FRAMES and abs(item.x) > 900000000 or abs(item.x) > _INT32_MAX:
            return M.MAV_MISSION_INVALID_PARAM5_X, "x (latitude) out of range"
        if item.frame in GLOBAL_FRAMES and abs(item.y) > 1800000000 or abs(item.y) > _INT32_MAX:
            return M.MAV_MISSION_INVALID_PARAM6_Y, "y (longitude) out of range"
        return item_problem(item, TargetLimits.from_params(self.vehicle.params), self._home_alt_m())

    def _commit(self, link, ack_to, items, completed: tuple | None = None, mission_type: int = MISSION) -> None:
        """Store ``items``; once on disk fly them and ACK ``ack_to`` (the message or upload to answer)."""

        def saved(error: str | None) -> None:
            if error is not None:
                self.out.statustext(M.MAV_SEVERITY_ERROR, f"Mission not saved ({error}): mission unchanged", link)
                self._ack(link, ack_to, M.MAV_MISSION_ERROR, mission_type)
                return
            self.vehicle.mission_replaced()
            self._completed = completed
            self.out.statustext(M.MAV_SEVERITY_INFO, f"Mission: {len(items)} items stored", link)
            self._ack(link, ack_to, M.MAV_MISSION_ACCEPTED, mission_type)

        self.store.replace(items, on_saved=saved)

    # --- download / clear / current -----------------------------------------
    def _request_list(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        count = len(self.store.items) if mtype == MISSION else 0
        self.out.reply(link, M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), count, mtype))

    def _request(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        items = self.store.items if mtype == MISSION else []
        if not 0 <= msg.seq < len(items):
            self._ack(link, msg, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[msg.seq]
        out = it.to_message(msg.get_srcSystem(), msg.get_srcComponent(), legacy=msg.get_type() == "MISSION_REQUEST")
        self.out.reply(link, out)

    def _clear(self, link, msg) -> None:
        mtype = getattr(msg, "mission_type", MISSION)
        self.order.acted(link, msg)
        if mtype in (MISSION, M.MAV_MISSION_TYPE_ALL):
            self._commit(link, msg, [], mission_type=mtype)
        else:
            self._ack(link, msg, M.MAV_MISSION_ACCEPTED, mtype)

    def _set_current(self, link, msg) -> None:
        self.order.acted(link, msg)
        ok = self.vehicle.set_mission_current(msg.seq)
        if not ok.ok:
            self.out.statustext(M.MAV_SEVERITY_WARNING, ok.reason, link)
        self.out.broadcast(self.out.telemetry.mission_current())

    def reached(self, seq: int) -> None:
        # Right after it: the plant's simulated time (the truth log's clock) and SYSTEM_TIME, whose
        # time_boot_ms is the vehicle's clock at the event.
        reached = M.MAVLink_mission_item_reached_message(seq)
        self.out.broadcast(reached)
        sim = self.out.telemetry.sim_time()
        if sim is not None:
            self.out.broadcast(sim)
        self.out.broadcast(self.out.telemetry.system_time())
        runner = self.vehicle.runner
        if runner is not self._run:  # a new run of the mission: what the last one reached is gone
            self._run, self._reached = runner, {}
        if sim is not None:
            self._reached[seq] = [reached, sim]

    def reached_record(self, seq: int) -> list | None:
        """The messages that announced item ``seq`` reached in the mission's current run, to send again:
        MISSION_ITEM_REACHED and SIM_TIME_S, whose ``time_boot_ms`` is the vehicle's clock at the event.
        None if this run has not reached it (or no run is flown). What a ground station that lost the
        announcement asks for (MAV_CMD_REQUEST_MESSAGE, param2 = seq)."""
        if self._run is None or self.vehicle.runner is not self._run:
            return None
        return self._reached.get(seq)
