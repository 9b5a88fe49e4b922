"""Telemetry messages built from the vehicle, and their rates.

This is the GCS side's one wire-unit boundary: degE7, mm, cm/s, cdeg and
PWM appear here and nowhere else in the autopilot.
"""
from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.gcs_wire import (ELEVATOR_SERVO, PWM_MID_US, SPAN_SERVO, THROTTLE_SERVO, elevator_to_pwm,
                                 span_to_pwm, throttle_to_pwm)

M = mavlink
# The identity ground stations key their mode tables and parameter encoding on.
AUTOPILOT_TYPE = M.MAV_AUTOPILOT_ARDUPILOTMEGA
VEHICLE_TYPE = M.MAV_TYPE_FIXED_WING
FIRMWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255   # 0.1.0, official release
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
           | M.MAV_SYS_STATUS_SENSOR_GPS)
# Geofence "healthy" (no fence here) so MAVProxy reports no breach; PREARM_CHECK set in health
# when arming would pass, which is what MAVSDK's is_armable reads.
CONTROL = (M.MAV_SYS_STATUS_GEOFENCE | M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)

# message id -> default interval in s (0: only on request); the streams REQUEST_DATA_STREAM groups
DEFAULT_INTERVALS_S = {
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    M.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.25,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_AOA_SSA: 0.25,
    M.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 5.0,
}
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (M.MAVLINK_MSG_ID_GPS_RAW_INT,),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                        M.MAVLINK_MSG_ID_MISSION_CURRENT),
    M.MAV_DATA_STREAM_RC_CHANNELS: (M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_AOA_SSA, M.MAVLINK_MSG_ID_SYSTEM_TIME),
}
STREAM_GROUPS[M.MAV_DATA_STREAM_ALL] = tuple(sorted({m for g in STREAM_GROUPS.values() for m in g}))


class Schedule:
    """Per-message intervals (wall clock) and when each is next due."""

    def __init__(self) -> None:
        self.interval_s = dict(DEFAULT_INTERVALS_S)
        self.next_s = {m: 0.0 for m in self.interval_s}

    def set_interval(self, msg_id: int, interval_s: float | None) -> None:
        """None or <= 0 disables; the message must be one we can build."""
        self.interval_s[msg_id] = interval_s if interval_s and interval_s > 0 else 0.0
        self.next_s[msg_id] = 0.0

    def reset(self, msg_id: int) -> None:
        self.set_interval(msg_id, DEFAULT_INTERVALS_S.get(msg_id))

    def due(self, now: float) -> list[int]:
        out = []
        for m, iv in self.interval_s.items():
            if iv > 0 and now >= self.next_s[m]:
                out.append(m)
                self.next_s[m] = max(self.next_s[m] + iv, now)
        return out

    def next_due(self) -> float:
        active = [self.next_s[m] for m, iv in self.interval_s.items() if iv > 0]
        return min(active) if active else math.inf


def _i(v: float, lo: int, hi: int) -> int:
    return int(max(lo, min(hi, round(v)))) if math.isfinite(v) else 0


class TelemetryBuilder:
    """Builds each telemetry message from the vehicle's current view."""

    def __init__(self, vehicle):
        self.v = vehicle

    def boot_ms(self) -> int:
        """Milliseconds of *simulated* time, as SITL autopilots count: plots and logs line up with physics."""
        s = self.v.state
        return int(s.flight_time_s * 1000) & 0xFFFFFFFF if s is not None else 0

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
        healthy = self.v.plant_alive()
        health = (SENSORS | CONTROL) if healthy else CONTROL & ~M.MAV_SYS_STATUS_PREARM_CHECK
        return M.MAVLink_sys_status_message(SENSORS | CONTROL, SENSORS | CONTROL, health, 0,
                                            12600, -1, -1, 0, 0, 0, 0, 0, 0)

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
        hdg = math.degrees(s.heading_rad) % 360.0
        return M.MAVLink_global_position_int_message(
            self.boot_ms(), _i(s.lat_deg * 1e7, -900000000, 900000000), _i(s.lon_deg * 1e7, -1800000000, 1800000000),
            _i(s.alt_m * 1000, -2**31, 2**31 - 1), _i((s.alt_m - home_alt) * 1000, -2**31, 2**31 - 1),
            _i(vn * 100, -32768, 32767), _i(ve * 100, -32768, 32767), _i(vd * 100, -32768, 32767),
            _i(hdg * 100, 0, 35999))

    def vfr_hud(self):
        s = self.v.state
        if s is None:
            return None
        thr = s.actuators.throttle_pct
        return M.MAVLink_vfr_hud_message(s.airspeed_m_s, s.ground_speed_m_s,
                                         _i(math.degrees(s.heading_rad) % 360.0, 0, 359),
                                         _i(thr, 0, 100), s.alt_m, s.climb_rate_m_s)

    def gps_raw_int(self):
        s = self.v.state
        if s is None:
            return M.MAVLink_gps_raw_int_message(0, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
        return M.MAVLink_gps_raw_int_message(
            int(s.time_s * 1e6), M.GPS_FIX_TYPE_3D_FIX, _i(s.lat_deg * 1e7, -900000000, 900000000),
            _i(s.lon_deg * 1e7, -1800000000, 1800000000), _i(s.alt_m * 1000, -2**31, 2**31 - 1),
            80, 120, _i(s.ground_speed_m_s * 100, 0, 65534), _i(math.degrees(s.heading_rad) % 360 * 100, 0, 35999), 14)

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
        return M.MAVLink_servo_output_raw_message(int((s.time_s if s else 0) * 1e6) & 0xFFFFFFFF, 0, *servos)

    def mission_current(self):
        v = self.v
        n = len(v.missions.items)
        state = (M.MISSION_STATE_NO_MISSION if n < 2 else
                 M.MISSION_STATE_ACTIVE if v.runner is not None and not v.runner.finished else
                 M.MISSION_STATE_COMPLETE if v.runner is not None else M.MISSION_STATE_NOT_STARTED)
        return M.MAVLink_mission_current_message(v.mission_current if n else 0, n, state, 0)

    def aoa_ssa(self):
        s = self.v.state
        return None if s is None else M.MAVLink_aoa_ssa_message(int(s.time_s * 1e6), math.degrees(s.x[1]), 0.0)

    def home_position(self):
        h = self.v.home
        if h is None:
            s = self.v.state
            if s is None:
                return None
            lat, lon, alt = s.lat_deg, s.lon_deg, s.alt_m
        else:
            lat, lon, alt = h.lat_deg, h.lon_deg, h.alt_m
        return M.MAVLink_home_position_message(_i(lat * 1e7, -900000000, 900000000),
                                               _i(lon * 1e7, -1800000000, 1800000000),
                                               _i(alt * 1000, -2**31, 2**31 - 1), 0.0, 0.0, 0.0,
                                               [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

    def system_time(self):
        return M.MAVLink_system_time_message(int(time.time() * 1e6), self.boot_ms())

    def autopilot_version(self):
        return M.MAVLink_autopilot_version_message(CAPABILITIES, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                   [0] * 8, 0, 0, 1, [0] * 18)

    _builders = {
        M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
        M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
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
