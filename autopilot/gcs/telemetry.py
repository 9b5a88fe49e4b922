"""Telemetry messages built from the vehicle, and their rates on each link.

This is the GCS side's one wire-unit boundary: degE7, mm, cm/s, cdeg and
PWM appear here and nowhere else in the autopilot.

Rates are kept per link, as ArduPilot keeps them per channel: a
SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM changes the rates of the link it
came on, never another ground station's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from typing import TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.gcs_wire import (
    ELEVATOR_SERVO,
    PWM_MID_US,
    RC_UNUSED,
    SIM_TIME_NAME,
    SPAN_SERVO,
    THROTTLE_SERVO,
    elevator_to_pwm,
    lever_to_pwm,
    span_to_pwm,
    stick_to_pwm,
    throttle_to_pwm,
)
from morph_core.longitudinal import I_ALPHA
from morph_core.wire_units import UINT16_MAX, clamp_int, heading_cdeg, heading_deg, lat_e7, lon_e7, m_s_to_cm_s, m_to_mm

from .boot_clock import BootClock

M = mavlink
# The identity ground stations key their mode tables and parameter encoding on.
AUTOPILOT_TYPE = M.MAV_AUTOPILOT_ARDUPILOTMEGA
VEHICLE_TYPE = M.MAV_TYPE_FIXED_WING
FIRMWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0, official release
# What is served, bit by bit: MAVLink 2 framing; MISSION_ITEM_INT and the legacy MISSION_ITEM both
# ways; COMMAND_INT; integers C-cast in PARAM_VALUE. Not: fence or rally lists (only empty ones),
# MAVFTP (every request gets a NAK), position or attitude targets, terrain, flight termination.
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
# The plant's simulated sensors: rate gyro and accelerometer (pitch rate, specific force), static
# and differential pressure (altitude, airspeed), GPS. No magnetometer, battery or RC receiver.
SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
)
# The control loops of a longitudinal autopilot: pitch rate and attitude, altitude (and airspeed,
# which has no bit of its own). No XY position control (the track is fixed), no geofence.
CONTROL_LOOPS = (
    M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
)
OUTPUTS = M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK  # healthy when arming would pass: what MAVSDK's is_armable reads
UNKNOWN_U16 = 65535

# message id -> default interval in s (0: only on request); the streams REQUEST_DATA_STREAM groups
DEFAULT_INTERVALS_S = {
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    M.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.25,
    M.MAVLINK_MSG_ID_RC_CHANNELS: 0.25,
    M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 0.5,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_AOA_SSA: 0.25,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 5.0,
}
# ArduPlane's stream groups, restricted to the messages this vehicle has.
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        M.MAVLINK_MSG_ID_MISSION_CURRENT,
        M.MAVLINK_MSG_ID_GPS_RAW_INT,
        M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
    ),
    M.MAV_DATA_STREAM_RC_CHANNELS: (M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, M.MAVLINK_MSG_ID_RC_CHANNELS),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_AOA_SSA),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_BATTERY_STATUS),
}
STREAM_GROUPS[M.MAV_DATA_STREAM_ALL] = tuple(sorted({m for g in STREAM_GROUPS.values() for m in g}))


class Schedule:
    """Per-message intervals (wall clock) and when each is next due, for one link."""

    def __init__(self) -> None:
        self.interval_s = dict(DEFAULT_INTERVALS_S)
        self.next_s = {m: 0.0 for m in self.interval_s}

    def set_interval(self, msg_id: int, interval_s: float | None) -> None:
        """None or <= 0 disables; the message must be one we can build."""
        self.interval_s[msg_id] = interval_s if interval_s and interval_s > 0 else 0.0
        self.next_s[msg_id] = 0.0

    def reset(self, msg_id: int) -> None:
        self.set_interval(msg_id, DEFAULT_INTERVALS_S.get(msg_id))

    def interval(self, msg_id: int) -> float:
        """The current interval in s (0: not streamed)."""
        return self.interval_s.get(msg_id, 0.0)

    def due(self, now: float) -> list[int]:
        out = []
        for m, iv in self.interval_s.items():
            if iv > 0 and now >= self.next_s[m]:
                out.append(m)
                nxt = self.next_s[m] + iv  # keeps the phase; late by a whole interval: no burst
                self.next_s[m] = nxt if nxt > now else now + iv
        return out

    def next_due(self) -> float:
        active = [self.next_s[m] for m, iv in self.interval_s.items() if iv > 0]
        return min(active) if active else math.inf


_Link = TypeVar("_Link")  # what the caller keys its links by


class LinkSchedules:
    """One :class:`Schedule` per link, made with the default rates when the link is first asked for."""

    def __init__(self) -> None:
        self._by_link: dict = {}

    def for_link(self, link) -> Schedule:
        sched = self._by_link.get(link)
        if sched is None:
            sched = self._by_link[link] = Schedule()
        return sched

    def due(self, links: Iterable[_Link], now: float) -> list[tuple[_Link, list[int]]]:
        """(link, message ids due on it) for every link with something due."""
        out: list[tuple[_Link, list[int]]] = []
        for link in links:
            ids = self.for_link(link).due(now)
            if ids:
                out.append((link, ids))
        return out


class TelemetryBuilder:
    """Builds each telemetry message from the vehicle's current view."""

    def __init__(self, vehicle, clock: BootClock | None = None):
        self.v = vehicle
        self.clock = clock or BootClock(lambda: vehicle.params.get("FS_PLANT_TIMEOUT"))

    def _boot_s(self) -> float:
        """Seconds since boot (:mod:`.boot_clock`): simulated time while the plant steps."""
        s = self.v.state
        return self.clock.seconds(s.flight_time_s if s is not None else None, self.v.armed)

    def boot_ms(self) -> int:
        return int(self._boot_s() * 1000.0) & 0xFFFFFFFF

    def boot_us(self) -> int:
        return int(self._boot_s() * 1e6)

    def heartbeat(self):
        v = self.v
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if v.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if v.mode != 0:
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            if v.mode == 10:
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        else:
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if v.plant_failsafe or v.gcs_failsafe:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(VEHICLE_TYPE, AUTOPILOT_TYPE, base, v.mode, status, 3)

    def build(self, msg_id: int):
        """The message for ``msg_id``, or None if it cannot be built now."""
        fn = self._builders.get(msg_id)
        return fn(self) if fn else None

    def can_build(self, msg_id: int) -> bool:
        return msg_id in self._builders

    def sys_status(self):
        v = self.v
        present = SENSORS | CONTROL_LOOPS | OUTPUTS | PREARM
        enabled = SENSORS | (CONTROL_LOOPS if v.mode != 0 else 0) | (OUTPUTS if v.armed else 0)
        if v.params.get("ARMING_CHECK"):
            enabled |= PREARM
        # no fence, so none breached: the geofence bit is healthy though neither present nor enabled, as
        # ArduPlane reports it without a fence (MAVProxy says "fence breach" when the health bit clears)
        health = CONTROL_LOOPS | OUTPUTS | M.MAV_SYS_STATUS_GEOFENCE
        if v.plant_alive():
            health |= SENSORS
        if not v.prearm_failure():
            health |= PREARM
        # no battery is modelled: voltage, current and charge say "not measured"
        return M.MAVLink_sys_status_message(present, enabled, health, 0, UNKNOWN_U16, -1, -1, 0, 0, 0, 0, 0, 0)

    def extended_sys_state(self):
        """In the air while armed, or while simulated time still advances (a real-time plant flies on)."""
        v = self.v
        if v.state is None:
            landed = M.MAV_LANDED_STATE_UNDEFINED
        else:
            self._boot_s()  # brings the clock's view of the plant up to date
            landed = M.MAV_LANDED_STATE_IN_AIR if v.armed or self.clock.stepping() else M.MAV_LANDED_STATE_ON_GROUND
        return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed)

    def battery_status(self):
        """The model has no energy store (thrust is a throttle percentage): every field says "not measured"."""
        return M.MAVLink_battery_status_message(
            0,
            M.MAV_BATTERY_FUNCTION_UNKNOWN,
            M.MAV_BATTERY_TYPE_UNKNOWN,
            32767,
            [UNKNOWN_U16] * 10,
            -1,
            -1,
            -1,
            -1,
            0,
            M.MAV_BATTERY_CHARGE_STATE_UNDEFINED,
            [0] * 4,
            0,
            0,
        )

    def rc_channels(self):
        """The pilot input the vehicle holds (from RC_CHANNELS_OVERRIDE or MANUAL_CONTROL); no RC
        receiver, so no channels until a ground station has sent sticks."""
        v = self.v
        chans = [RC_UNUSED] * 18
        count = 0
        if v.pilot_input_heard:
            count = 4
            chans[0:4] = [
                PWM_MID_US,
                stick_to_pwm(v.manual.elevator_rad / v.params.get("ELEV_LIMIT")),
                lever_to_pwm(v.manual.throttle_pct / 100.0),
                PWM_MID_US,
            ]
        return M.MAVLink_rc_channels_message(self.boot_ms(), count, *chans, 255)

    def nav_controller_output(self):
        """What the controller aims at: the trim pitch, the track, the target errors (target - now)."""
        v, s = self.v, self.v.state
        if s is None:
            return None
        hdg = heading_deg(s.heading_rad)
        target = v.target if v.armed and v.mode != 0 else None
        trim = v.controller.trim if target is not None and v.controller is not None else None
        pitch_deg = math.degrees(trim.theta_rad if trim is not None else s.x[2])
        alt_err = target.alt_m - s.alt_m if target is not None else 0.0
        spd_err = target.airspeed_m_s - s.airspeed_m_s if target is not None else 0.0
        dist = v.distance_to_nav_point_m()
        return M.MAVLink_nav_controller_output_message(
            0.0, pitch_deg, hdg, hdg, clamp_int(dist if dist is not None else 0.0, 0, 65535), alt_err, spd_err, 0.0
        )

    def attitude(self):
        s = self.v.state
        if s is None:
            return None
        return M.MAVLink_attitude_message(self.boot_ms(), 0.0, s.x[2], s.heading_rad, 0.0, s.x[3], 0.0)

    def global_position_int(self):
        s = self.v.state
        if s is None:
            return None
        home_alt = self.v.home.alt_m if self.v.home else s.alt_m
        vn, ve, vd = s.vel_ned_m_s
        return M.MAVLink_global_position_int_message(
            self.boot_ms(),
            lat_e7(s.lat_deg),
            lon_e7(s.lon_deg),
            m_to_mm(s.alt_m),
            m_to_mm(s.alt_m - home_alt),
            m_s_to_cm_s(vn),
            m_s_to_cm_s(ve),
            m_s_to_cm_s(vd),
            heading_cdeg(s.heading_rad),
        )

    def vfr_hud(self):
        s = self.v.state
        if s is None:
            return None
        thr = s.actuators.throttle_pct
        return M.MAVLink_vfr_hud_message(
            s.airspeed_m_s,
            s.ground_speed_m_s,
            heading_deg(s.heading_rad),
            clamp_int(thr, 0, 100),
            s.alt_m,
            s.climb_rate_m_s,
        )

    def gps_raw_int(self):
        s = self.v.state
        if s is None:
            return M.MAVLink_gps_raw_int_message(0, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
        return M.MAVLink_gps_raw_int_message(
            self.boot_us(),
            M.GPS_FIX_TYPE_3D_FIX,
            lat_e7(s.lat_deg),
            lon_e7(s.lon_deg),
            m_to_mm(s.alt_m),
            80,
            120,
            m_s_to_cm_s(s.ground_speed_m_s, 0, UINT16_MAX - 1),  # 65535: unknown
            heading_cdeg(s.heading_rad),
            14,
        )

    def servo_output_raw(self):
        cmd = self.v.last_command
        s = self.v.state
        servos = [PWM_MID_US] * 16
        if s is not None:
            a = s.actuators
            servos[ELEVATOR_SERVO - 1] = elevator_to_pwm(a.elevator_rad)
            servos[THROTTLE_SERVO - 1] = throttle_to_pwm(a.throttle_pct)
            servos[SPAN_SERVO - 1] = span_to_pwm(a.span_ratio)
        elif cmd is None:
            servos[THROTTLE_SERVO - 1] = throttle_to_pwm(0.0)
        return M.MAVLink_servo_output_raw_message(self.boot_us() & 0xFFFFFFFF, 0, *servos)

    def mission_current(self):
        v = self.v
        n = len(v.missions.items)
        state = (
            M.MISSION_STATE_NO_MISSION
            if n < 2
            else M.MISSION_STATE_ACTIVE
            if v.runner is not None and not v.runner.finished
            else M.MISSION_STATE_COMPLETE
            if v.mission_complete
            else M.MISSION_STATE_NOT_STARTED
        )
        return M.MAVLink_mission_current_message(v.mission_current if n else 0, n, state, 0)

    def aoa_ssa(self):
        s = self.v.state
        return None if s is None else M.MAVLink_aoa_ssa_message(self.boot_us(), math.degrees(s.x[I_ALPHA]), 0.0)

    def home_position(self):
        h = self.v.home
        if h is None:
            s = self.v.state
            if s is None:
                return None
            lat, lon, alt = s.lat_deg, s.lon_deg, s.alt_m
        else:
            lat, lon, alt = h.lat_deg, h.lon_deg, h.alt_m
        return M.MAVLink_home_position_message(
            lat_e7(lat),
            lon_e7(lon),
            m_to_mm(alt),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            0,
        )

    def system_time(self):
        return M.MAVLink_system_time_message(int(time.time() * 1e6), self.boot_ms())

    def sim_time(self):
        """The plant's simulated time (s, the truth log's ``time_s``) at this ``time_boot_ms``, as the
        NAMED_VALUE_FLOAT ``SIM_TIME_S``: what lets a ground station put its events on the truth log's
        axis (the boot clock also counts the wall time the plant was held). None before plant data."""
        s = self.v.state
        if s is None:
            return None
        return M.MAVLink_named_value_float_message(self.boot_ms(), SIM_TIME_NAME.encode(), float(s.time_s))

    def autopilot_version(self):
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18
        )

    _builders = {
        M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
        M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
        M.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
        M.MAVLINK_MSG_ID_RC_CHANNELS: rc_channels,
        M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: nav_controller_output,
        M.MAVLINK_MSG_ID_ATTITUDE: attitude,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
        M.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
        M.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
        M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: servo_output_raw,
        M.MAVLINK_MSG_ID_MISSION_CURRENT: mission_current,
        M.MAVLINK_MSG_ID_AOA_SSA: aoa_ssa,
        M.MAVLINK_MSG_ID_HOME_POSITION: home_position,
        M.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
        M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
    }
