"""COMMAND_LONG / COMMAND_INT (always answered with COMMAND_ACK) and the other inputs.

Both command forms become one :class:`CommandArgs` (param1..param7 and the
frame), so every handler serves both. Unused command params may be NaN:
handlers read only the params they need, and check those. SET_MODE is
answered with a COMMAND_ACK too, for command 11 (its message id), as
ArduPilot answers it. Requested messages and stream-rate changes belong to
the link the request came on. A request for MISSION_ITEM_REACHED names the
item in param2 and is answered with that item's announcement once more
(MISSION_ITEM_REACHED, then SIM_TIME_S with the vehicle's clock at the
event), or DENIED if the mission's current run has not reached it: how a
ground station on a lossy link learns what it did not hear.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.gcs_wire import (
    ELEVATOR_SERVO,
    PWM_MAX_US,
    PWM_MIN_US,
    SPAN_SERVO,
    THROTTLE_SERVO,
    pwm_to_lever,
    pwm_to_span,
    pwm_to_stick,
)
from morph_core.wire_units import e7_to_deg

from ..vehicle import FORCE_MAGIC, Result
from .telemetry import STREAM_GROUPS

M = mavlink
ACCEPTED, DENIED, UNSUPPORTED, FAILED = (
    M.MAV_RESULT_ACCEPTED,
    M.MAV_RESULT_DENIED,
    M.MAV_RESULT_UNSUPPORTED,
    M.MAV_RESULT_FAILED,
)
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND = 129, 7  # MAVFTP opcode and error code
SET_MODE_ACK_COMMAND = M.MAVLINK_MSG_ID_SET_MODE  # ArduPilot acknowledges SET_MODE as "command 11"
ABSOLUTE_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
SERVO_DRIVEN = {ELEVATOR_SERVO: "elevator", THROTTLE_SERVO: "throttle"}
LOCKSTEP_NOTICE = "Lockstep SITL: simulated time runs as fast as the CPU allows, faster than real time"


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


@dataclass(frozen=True)
class CommandArgs:
    """A COMMAND_LONG or COMMAND_INT as one shape: param5/param6 are COMMAND_INT's x/y (as sent,
    degE7 in global frames), param7 its z; ``frame`` is None for COMMAND_LONG."""

    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    param5: float
    param6: float
    param7: float
    frame: int | None

    @classmethod
    def from_msg(cls, msg) -> CommandArgs:
        if msg.get_type() == "COMMAND_INT":
            return cls(
                msg.command,
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                float(msg.x),
                float(msg.y),
                msg.z,
                msg.frame,
            )
        return cls(
            msg.command, msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7, None
        )

    def position_deg(self) -> tuple[float, float]:
        """(lat, lon) in degrees: COMMAND_INT carries degE7 integers, COMMAND_LONG degrees."""
        if self.frame is not None:
            return e7_to_deg(self.param5), e7_to_deg(self.param6)
        return self.param5, self.param6


class CommandService:
    def __init__(self, vehicle, outbox, schedules, telemetry, system_id: int, reached_record=None):
        self.v = vehicle
        # seq -> the messages that announced mission item seq reached (MissionService.reached_record)
        self.reached_record = reached_record
        self.out = outbox
        self.schedules = schedules  # LinkSchedules: each link's stream rates
        self.telemetry = telemetry
        self.system_id = system_id
        self._link = None  # the link of the command being served
        self._after: list = []
        self._table = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._arm,
            M.MAV_CMD_DO_SET_MODE: self._set_mode,
            M.MAV_CMD_DO_CHANGE_SPEED: self._change_speed,
            M.MAV_CMD_DO_CHANGE_ALTITUDE: self._change_altitude,
            M.MAV_CMD_MISSION_START: self._mission_start,
            M.MAV_CMD_DO_SET_ACTUATOR: self._set_actuator,
            M.MAV_CMD_DO_SET_SERVO: self._set_servo,
            M.MAV_CMD_DO_REPOSITION: self._reposition,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda m: self.v.set_mode(11),
            M.MAV_CMD_NAV_LOITER_UNLIM: lambda m: self.v.set_mode(12),
            M.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_interval,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda m: self._send_msg(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
            M.MAV_CMD_GET_HOME_POSITION: lambda m: self._send_msg(M.MAVLINK_MSG_ID_HOME_POSITION),
        }

    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.system_id)

    def handle(self, link, msg) -> bool:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg):
                self._command(link, msg)
        elif kind == "SET_MODE":
            if msg.target_system == self.system_id:
                self._set_mode_msg(link, msg)
        elif kind == "MANUAL_CONTROL":
            if msg.target == self.system_id:
                # x > 0 is stick forward, nose down: positive elevator in this model (C_M_de < 0)
                self.v.manual_input(
                    msg.x / 1000.0 if _finite(msg.x) else 0.0, max(0.0, msg.z) / 1000.0 if _finite(msg.z) else 0.0
                )
        elif kind == "RC_CHANNELS_OVERRIDE":
            if msg.target_system == self.system_id:
                self._rc_override(msg)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self.out.reply(link, M.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))
        elif kind == "FILE_TRANSFER_PROTOCOL":
            self._ftp_nak(link, msg)
        elif kind == "REQUEST_DATA_STREAM":
            if msg.target_system == self.system_id:
                self._data_stream(link, msg)
        else:
            return False
        return True

    # --- COMMAND_LONG / COMMAND_INT ------------------------------------------
    def _command(self, link, msg) -> None:
        handler = self._table.get(msg.command)
        if handler is None:
            result, reason = UNSUPPORTED, ""
        else:
            self._link = link
            try:
                r = handler(CommandArgs.from_msg(msg))
            except (ValueError, OverflowError) as exc:
                r = Result(False, f"bad parameter: {exc}")
            finally:
                self._link = None
            if isinstance(r, int):
                result, reason = r, ""
            else:
                result, reason = (ACCEPTED, "") if r.ok else (DENIED, r.reason)
        self._ack(link, msg, msg.command, result, reason)
        for out in self._after:  # requested messages follow their ACK, on the asking link
            self.out.reply(link, out)
        self._after.clear()

    def _ack(self, link, msg, command: int, result: int, reason: str = "") -> None:
        if reason:
            self.out.statustext(M.MAV_SEVERITY_WARNING, reason, link)
        self.out.reply(
            link, M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _set_mode_msg(self, link, msg) -> None:
        """SET_MODE: only custom modes (ArduPlane numbers), answered like a command."""
        if not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            r = Result(False, "SET_MODE: only custom modes are supported")
        else:
            r = self.v.set_mode(msg.custom_mode)
        self._ack(link, msg, SET_MODE_ACK_COMMAND, ACCEPTED if r.ok else DENIED, r.reason)

    def _arm(self, msg) -> Result:
        force = _finite(msg.param2) and msg.param2 == FORCE_MAGIC
        if msg.param1 not in (0.0, 1.0):
            return Result(False, "arm: param1 must be 0 (disarm) or 1 (arm)")
        if msg.param1 == 0.0:
            return self.v.disarm(force)
        was_armed = self.v.armed
        r = self.v.arm(force)
        if r.ok and not was_armed:
            # the boot time of the arming, ahead of the ACK: a client counts flight time from it
            self.out.broadcast(self.telemetry.system_time())
            if self.v.slot.lockstep:
                # a ground station's view runs faster than real time from now on: say so once per arming
                self.out.statustext(M.MAV_SEVERITY_INFO, LOCKSTEP_NOTICE)
        return r

    def _set_mode(self, msg) -> Result:
        if not (_finite(msg.param1) and int(msg.param1) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return Result(False, "DO_SET_MODE: only custom modes are supported")
        if not (_finite(msg.param2) and msg.param2 == int(msg.param2)):
            return Result(False, f"DO_SET_MODE: {msg.param2:g} is not a mode number")
        return self.v.set_mode(int(msg.param2))

    def _change_speed(self, msg) -> Result:
        if _finite(msg.param1) and int(msg.param1) not in (0, 1):  # 0 airspeed, 1 ground speed (= airspeed here)
            return Result(False, "DO_CHANGE_SPEED: only airspeed is supported")
        if not _finite(msg.param2) or msg.param2 <= 0:
            return Result(True)  # -1 (or NaN): no change
        return self.v.change_speed(float(msg.param2))

    def _change_altitude(self, msg) -> Result:
        if not _finite(msg.param1):
            return Result(False, "DO_CHANGE_ALTITUDE: param1 altitude missing")
        alt = float(msg.param1)
        if msg.frame is not None:
            frame = msg.frame
        else:
            frame = int(msg.param2) if _finite(msg.param2) else M.MAV_FRAME_GLOBAL
        if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            if self.v.home is None:
                return Result(False, "relative altitude needs a home (arm first)")
            alt += self.v.home.alt_m
        return self.v.change_altitude(alt)

    def _mission_start(self, msg) -> Result:
        """param1 is the first item (0 = the start, item 1); it must be an item of the mission."""
        n = len(self.v.missions.items)
        first = msg.param1
        if not (_finite(first) and first == int(first) and 0 <= first < max(n, 1)):
            return Result(False, f"MISSION_START: first item {first:g} is not in the mission (0..{max(n - 1, 0)})")
        return self.v.mission_start(max(1, int(first)))

    def _set_actuator(self, msg) -> Result:
        """Actuator 1 (param1) is the span: -1..1 -> xi 0..1; NaN leaves it; param7 must be 0."""
        if _finite(msg.param7) and int(msg.param7) != 0:
            return Result(False, "DO_SET_ACTUATOR: only actuator set 0 (span on actuator 1)")
        if not _finite(msg.param1):
            return Result(True)
        if not -1.0 <= msg.param1 <= 1.0:
            return Result(False, "DO_SET_ACTUATOR: value must be in [-1, 1]")
        return self.v.set_span((msg.param1 + 1.0) / 2.0)

    def _set_servo(self, msg) -> Result:
        """Servo param1 (ArduPilot's numbering) to param2. Servo 5 is the span: a PWM of 1000..2000 us
        is xi 0..1 (as SERVO_OUTPUT_RAW reports it), and -1..1 is the same travel in the range MAVSDK's
        ``set_actuator`` documents (it sends that value unchanged to an ArduPilot). The span then stays
        pinned, as with DO_SET_ACTUATOR."""
        servo, value = msg.param1, msg.param2
        if not (_finite(servo) and servo == int(servo)):
            return Result(False, "DO_SET_SERVO: param1 must be a servo number")
        servo = int(servo)
        if servo in SERVO_DRIVEN:
            return Result(False, f"DO_SET_SERVO: servo {servo} is the {SERVO_DRIVEN[servo]}, driven by the autopilot")
        if servo != SPAN_SERVO:
            return Result(False, f"DO_SET_SERVO: no actuator on servo {servo} (the span is servo {SPAN_SERVO})")
        if not _finite(value):
            return Result(False, "DO_SET_SERVO: param2 (PWM) missing")
        if -1.0 <= value <= 1.0:
            return self.v.set_span((value + 1.0) / 2.0)
        if PWM_MIN_US <= value <= PWM_MAX_US:
            return self.v.set_span(pwm_to_span(value))
        return Result(False, f"DO_SET_SERVO: {value:g} is neither a PWM of {PWM_MIN_US}..{PWM_MAX_US} us nor -1..1")

    def _reposition(self, msg) -> Result:
        """Fly to a point: its altitude (NaN keeps it) and param1 speed become the GUIDED target; the
        point is flown to along the track. param2 bit 0 switches to GUIDED (after every check)."""
        lat, lon = msg.position_deg()
        if not (_finite(lat) and _finite(lon) and abs(lat) <= 90.0 and abs(lon) <= 180.0):
            return Result(False, "DO_REPOSITION: latitude/longitude missing or out of range")
        frame = msg.frame if msg.frame is not None else M.MAV_FRAME_GLOBAL
        if frame not in ABSOLUTE_FRAMES + RELATIVE_FRAMES:
            return Result(False, f"DO_REPOSITION: frame {frame} not supported (global frames only)")
        alt = None
        if _finite(msg.param7):
            alt = float(msg.param7)
            if frame in RELATIVE_FRAMES:
                if self.v.home is None:
                    return Result(False, "relative altitude needs a home (arm first)")
                alt += self.v.home.alt_m
        elif not math.isnan(msg.param7):
            return Result(False, "DO_REPOSITION: altitude must be finite (NaN keeps it)")
        speed = float(msg.param1) if _finite(msg.param1) and msg.param1 > 0 else None
        flags = int(msg.param2) if _finite(msg.param2) and 0 <= msg.param2 < 2**31 else 0
        return self.v.reposition(lat, lon, alt, speed, bool(flags & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE))

    def _send_msg(self, msg_id: int) -> int:
        out = self.telemetry.build(msg_id)
        if out is None:
            return M.MAV_RESULT_TEMPORARILY_REJECTED if self.telemetry.can_build(msg_id) else UNSUPPORTED
        self._after.append(out)
        return ACCEPTED

    def _request_message(self, msg) -> int | Result:
        if not _finite(msg.param1):
            return DENIED
        if msg.param1 == M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED and self.reached_record is not None:
            return self._reached_again(msg.param2)
        return self._send_msg(int(msg.param1))

    def _reached_again(self, seq: float) -> int | Result:
        """MISSION_ITEM_REACHED of item ``seq`` (param2) once more, with its SIM_TIME_S of the event."""
        if not (_finite(seq) and seq == int(seq) and 0 <= seq <= 0xFFFF):
            return Result(False, "MISSION_ITEM_REACHED request: param2 must be a mission item's number")
        record = self.reached_record(int(seq))
        if record is None:
            return Result(False, f"item {int(seq)} has not been reached in this run of the mission")
        self._after.extend(record)
        return ACCEPTED

    def _set_interval(self, msg) -> int:
        if not (_finite(msg.param1) and _finite(msg.param2)):
            return DENIED
        msg_id, interval_us = int(msg.param1), msg.param2
        if not self.telemetry.can_build(msg_id) or msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return UNSUPPORTED
        if interval_us < -1:  # -1 disables, 0 restores the default, > 0 is an interval
            return DENIED
        schedule = self.schedules.for_link(self._link)
        if interval_us == 0:
            schedule.reset(msg_id)
        elif interval_us < 0:
            schedule.set_interval(msg_id, None)
        else:
            schedule.set_interval(msg_id, max(interval_us / 1e6, 0.005))
        return ACCEPTED

    def _get_interval(self, msg) -> int:
        """MESSAGE_INTERVAL for param1 on this link: -1 not streamed, 0 not available, else us."""
        if not (_finite(msg.param1) and 0 <= msg.param1 < 2**24):
            return DENIED
        msg_id = int(msg.param1)
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            interval_us = 1_000_000
        elif not self.telemetry.can_build(msg_id):
            interval_us = 0
        else:
            iv = self.schedules.for_link(self._link).interval(msg_id)
            interval_us = round(iv * 1e6) if iv > 0 else -1
        self._after.append(M.MAVLink_message_interval_message(msg_id & 0xFFFF, interval_us))
        return ACCEPTED

    # --- other inputs ------------------------------------------------------
    def _rc_override(self, msg) -> None:
        pitch, thr = msg.chan2_raw, msg.chan3_raw
        if pitch in (0, 65535) and thr in (0, 65535):
            return
        cur = self.v.manual
        lim = self.v.params.get("ELEV_LIMIT")
        e = cur.elevator_rad / lim
        t = cur.throttle_pct / 100.0
        if pitch not in (0, 65535):
            e = pwm_to_stick(pitch)
        if thr not in (0, 65535):
            t = pwm_to_lever(thr)
        self.v.manual_input(e, t)

    def _data_stream(self, link, msg) -> None:
        schedule = self.schedules.for_link(link)
        for msg_id in STREAM_GROUPS.get(msg.req_stream_id, ()):
            if msg.start_stop and msg.req_message_rate > 0:
                schedule.set_interval(msg_id, 1.0 / msg.req_message_rate)
            elif msg.start_stop:
                schedule.reset(msg_id)
            else:
                schedule.set_interval(msg_id, None)

    def _ftp_nak(self, link, msg) -> None:
        """Every MAVFTP request gets a NAK, so a GCS falls back to the parameter protocol at once."""
        p = bytes(msg.payload)
        if len(p) < 12:
            return
        payload = bytearray(251)
        payload[0:2] = p[0:2]  # seq (echoed; spec says seq + 1)
        seq = (int.from_bytes(p[0:2], "little") + 1) & 0xFFFF
        payload[0:2] = seq.to_bytes(2, "little")
        payload[2] = p[2]  # session
        payload[3] = FTP_NAK
        payload[4] = 1  # size of data
        payload[5] = p[3]  # req_opcode
        payload[12] = FTP_ERR_UNKNOWN_COMMAND
        self.out.reply(
            link,
            M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)),
        )
