"""What ground stations see of the vehicle, in process: per-link rates, chunked texts, SET_MODE's
ACK, the new telemetry, DO_SET_SERVO, DO_REPOSITION, truthful status bits, the boot clock, mission
restarts and the GCS failsafe default. The same items against MAVProxy and MAVSDK are in
``test_third_party_gcs.py``."""

import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from vehicle_doubles import RecordingLink, make_loop, small_mission, step

from autopilot.gcs.boot_clock import BootClock
from autopilot.gcs.telemetry import CAPABILITIES
from morph_core.gcs_wire import StatustextAssembler, pwm_to_span, statustext_chunks
from morph_core.mission_item import MissionItem
from morph_core.simlink import PlantIdentity

RUN = PlantIdentity(11, True)
ATT, HUD = M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_VFR_HUD


@pytest.fixture(scope="module")
def trims():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.trim_cache import TrimCache
    from morph_core.airframe import load_airframe

    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


@pytest.fixture
def two_links(tmp_path, trims):
    a, b = RecordingLink("a"), RecordingLink("b")
    loop = make_loop(tmp_path, trims, [a, b])
    step(loop, 0, RUN)
    yield loop, a, b
    loop.close()


def command(link, loop, cmd, *params, frame=None):
    p = list(params) + [math.nan] * (7 - len(params))
    if frame is None:
        link.feed(loop, M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
    else:
        x, y = (int(p[4]) if math.isfinite(p[4]) else 0), (int(p[5]) if math.isfinite(p[5]) else 0)
        link.feed(loop, M.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, *p[:4], x, y, p[6]))
    ack = [m for m in link.of("COMMAND_ACK") if m.command == cmd][-1]
    return ack.result


def run_housekeeping(loop, seconds: float, t0: float) -> None:
    """Housekeeping ticks every 2 ms over [t0, t0 + seconds)."""
    for k in range(round(seconds / 0.002)):
        loop._housekeeping(t0 + k * 0.002)


# ------------------------------------------------------------------ per-link stream rates


def test_message_rates_are_kept_per_link(two_links):
    loop, a, b = two_links
    assert command(a, loop, M.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, -1) == M.MAV_RESULT_ACCEPTED
    b.feed(loop, M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_EXTRA2, 20, 1))  # VFR_HUD 20 Hz
    a.sent.clear(), b.sent.clear()
    run_housekeeping(loop, 1.0, time.monotonic() + 1.0)
    assert len(a.of("ATTITUDE")) == 0 and len(b.of("ATTITUDE")) == 10  # B keeps its default 10 Hz
    assert len(a.of("VFR_HUD")) == 4 and len(b.of("VFR_HUD")) == 20  # A keeps its default 4 Hz
    # each link answers GET_MESSAGE_INTERVAL with its own rate
    assert command(a, loop, M.MAV_CMD_GET_MESSAGE_INTERVAL, ATT) == M.MAV_RESULT_ACCEPTED
    assert command(b, loop, M.MAV_CMD_GET_MESSAGE_INTERVAL, ATT) == M.MAV_RESULT_ACCEPTED
    assert a.of("MESSAGE_INTERVAL")[-1].interval_us == -1
    assert b.of("MESSAGE_INTERVAL")[-1].interval_us == 100_000
    assert command(a, loop, M.MAV_CMD_GET_MESSAGE_INTERVAL, 31999) == M.MAV_RESULT_ACCEPTED
    assert a.of("MESSAGE_INTERVAL")[-1].interval_us == 0  # not a message we have
    # 0 restores the default on that link only
    assert command(a, loop, M.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, 0) == M.MAV_RESULT_ACCEPTED
    command(a, loop, M.MAV_CMD_GET_MESSAGE_INTERVAL, ATT)
    assert a.of("MESSAGE_INTERVAL")[-1].interval_us == 100_000


def test_requested_messages_go_to_the_asking_link_only(two_links):
    loop, a, b = two_links
    for msg_id in (
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_RC_CHANNELS,
        M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
        M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    ):
        b.sent.clear()
        assert command(a, loop, M.MAV_CMD_REQUEST_MESSAGE, msg_id) == M.MAV_RESULT_ACCEPTED
        kinds = [m.get_type() for m in a.sent]
        assert M.mavlink_map[msg_id].msgname in kinds, msg_id
        assert kinds.index("COMMAND_ACK") < kinds.index(M.mavlink_map[msg_id].msgname)  # after its ACK
        assert not any(m.get_type() == M.mavlink_map[msg_id].msgname for m in b.sent)


# ------------------------------------------------------------------ STATUSTEXT chunks


def test_long_statustexts_go_out_in_chunks_and_come_back_whole(two_links):
    loop, a, _ = two_links
    text = "Disarm refused in flight (force with param2 = 21196)"
    assert len(text) > 50
    loop.out.statustext(M.MAV_SEVERITY_WARNING, text, a)
    loop.out.statustext(M.MAV_SEVERITY_INFO, "x" * 100, a)  # a multiple of 50: an empty chunk ends it
    loop.out.statustext(M.MAV_SEVERITY_INFO, "short", a)
    chunks = a.of("STATUSTEXT")
    assert [(c.chunk_seq, len(c.text)) for c in chunks] == [(0, 50), (1, 2), (0, 50), (1, 50), (2, 0), (0, 5)]
    assert chunks[0].id == chunks[1].id != 0 and chunks[2].id == chunks[3].id == chunks[4].id != chunks[0].id
    assert chunks[5].id == 0
    assert a.texts() == [text, "x" * 100, "short"]


def test_statustext_chunks_are_capped_and_the_assembler_survives_hostile_chunks():
    assert [len(c) for c in statustext_chunks("y" * 1000)] == [50] * 5 + [0]
    assert statustext_chunks("é") == [b"?"]  # ASCII on the wire
    mav = M.MAVLink(None, 1, 1)
    asm = StatustextAssembler(max_pending=4)
    hostile = [
        M.MAVLink_statustext_message(4, b"z" * 50, 7, 255),  # a last chunk never reached
        M.MAVLink_statustext_message(4, b"tail", 8, 3),
    ]  # chunks 0..2 never sent
    hostile += [M.MAVLink_statustext_message(4, b"q" * 50, i, 0) for i in range(100, 140)]  # many open ids
    rx = M.MAVLink(None, 255, 190)
    for m in hostile:
        assert asm.add(rx.parse_char(m.pack(mav))) is None
    assert len(asm._pending) <= 4
    # a duplicate first chunk restarts that id; a text still completes afterwards
    for m in (
        M.MAVLink_statustext_message(4, b"a" * 50, 9, 0),
        M.MAVLink_statustext_message(4, b"b" * 50, 9, 0),
        M.MAVLink_statustext_message(4, b"end", 9, 1),
    ):
        out = asm.add(rx.parse_char(m.pack(mav)))
    assert out == "b" * 50 + "end"


# ------------------------------------------------------------------ SET_MODE, status bits, capabilities


def test_set_mode_is_acknowledged_as_command_11(two_links):
    loop, a, _ = two_links
    a.feed(loop, M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15))
    ack = a.of("COMMAND_ACK")[-1]
    assert (ack.command, ack.result, ack.target_system) == (M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_ACCEPTED, 255)
    assert loop.v.mode == 15
    a.feed(loop, M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 7))  # not a mode
    assert a.of("COMMAND_ACK")[-1].result == M.MAV_RESULT_DENIED and loop.v.mode == 15
    a.feed(loop, M.MAVLink_set_mode_message(1, 0, 12))  # no custom-mode flag
    assert a.of("COMMAND_ACK")[-1].result == M.MAV_RESULT_DENIED and loop.v.mode == 15
    a.feed(loop, M.MAVLink_set_mode_message(9, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12))  # another vehicle
    assert len(a.of("COMMAND_ACK")) == 3 and loop.v.mode == 15


def test_sys_status_reports_what_exists(two_links):
    loop, a, _ = two_links
    st = loop.telemetry.sys_status()
    for absent in (
        M.MAV_SYS_STATUS_GEOFENCE,
        M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL,
        M.MAV_SYS_STATUS_SENSOR_BATTERY,
        M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER,
        M.MAV_SYS_STATUS_SENSOR_3D_MAG,
    ):
        assert not st.onboard_control_sensors_present & absent
    # no fence, none breached: healthy though absent, as ArduPlane says it (MAVProxy: "fence breach" otherwise)
    assert st.onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE
    assert not st.onboard_control_sensors_enabled & M.MAV_SYS_STATUS_GEOFENCE
    assert st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK  # LOITER with plant data: armable
    assert not st.onboard_control_sensors_enabled & M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS  # disarmed
    assert st.voltage_battery == 65535 and st.current_battery == -1 and st.battery_remaining == -1
    loop.v.missions.replace(small_mission())
    assert loop.v.set_mode(10).ok
    loop.v.missions.replace([])  # AUTO without a mission: not armable
    assert not loop.telemetry.sys_status().onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    loop.v.set_mode(0)  # MANUAL: no control loop enabled
    assert not loop.telemetry.sys_status().onboard_control_sensors_enabled & M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    bat = loop.telemetry.battery_status()
    assert bat.voltages[0] == 65535 and bat.battery_remaining == -1 and bat.current_battery == -1


def test_capabilities_match_what_is_served(two_links):
    loop, a, _ = two_links
    served = {
        M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT,
        M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    }
    assert sum(served) == CAPABILITIES
    # MISSION_FLOAT: a legacy MISSION_REQUEST is answered with a MISSION_ITEM
    loop.v.missions.replace(small_mission())
    a.feed(loop, M.MAVLink_mission_request_message(1, 1, 1, 0))
    assert a.of("MISSION_ITEM")[-1].seq == 1
    # no fence, no rally (MISSION_FENCE / MISSION_RALLY not set): uploads refused
    a.feed(loop, M.MAVLink_mission_count_message(1, 1, 3, M.MAV_MISSION_TYPE_FENCE))
    assert a.of("MISSION_ACK")[-1].type == M.MAV_MISSION_UNSUPPORTED
    # no FTP: a NAK
    payload = [0] * 251
    payload[3] = 4
    a.feed(loop, M.MAVLink_file_transfer_protocol_message(0, 1, 1, payload))
    assert a.of("FILE_TRANSFER_PROTOCOL")[-1].payload[3] == 129


# ------------------------------------------------------------------ the new telemetry


def test_extended_sys_state_in_air_while_armed(two_links):
    loop, a, _ = two_links
    ess = loop.telemetry.extended_sys_state
    assert ess().landed_state == M.MAV_LANDED_STATE_ON_GROUND and ess().vtol_state == M.MAV_VTOL_STATE_UNDEFINED
    loop.v.set_mode(15)
    assert loop.v.arm().ok
    assert ess().landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert loop.v.disarm(force=True).ok
    step(loop, 10_000, RUN)  # the step in flight when it disarmed
    assert ess().landed_state == M.MAV_LANDED_STATE_IN_AIR  # simulated time still moved a moment ago


def test_rc_channels_are_the_pilot_input_and_nav_output_the_target_errors(two_links):
    loop, a, _ = two_links
    rc = loop.telemetry.rc_channels()
    assert rc.chancount == 0 and rc.chan2_raw == 65535 and rc.rssi == 255  # no receiver, no sticks yet
    a.feed(loop, M.MAVLink_rc_channels_override_message(1, 1, 0, 1750, 1300, 0, 0, 0, 0, 0))
    rc = loop.telemetry.rc_channels()
    assert (rc.chancount, rc.chan1_raw, rc.chan2_raw, rc.chan3_raw, rc.chan4_raw) == (4, 1500, 1750, 1300, 1500)
    loop.v.set_mode(15)
    assert command(a, loop, M.MAV_CMD_DO_CHANGE_ALTITUDE, 5030.0, M.MAV_FRAME_GLOBAL) == M.MAV_RESULT_ACCEPTED
    assert loop.v.arm().ok
    nco = loop.telemetry.nav_controller_output()
    assert nco.alt_error == pytest.approx(30.0) and nco.aspd_error == pytest.approx(0.0, abs=1e-6)
    assert nco.nav_pitch == pytest.approx(math.degrees(loop.v.controller.trim.theta_rad), rel=1e-6)


def test_boot_clock_runs_on_the_wall_while_held_and_on_simulated_time_while_stepping():
    wall = [100.0]
    clock = BootClock(lambda: 1.0, wall=lambda: wall[0])
    assert clock.seconds(None) == 0.0
    wall[0] += 2.0
    assert clock.seconds(0.0) == pytest.approx(2.0)  # no plant step yet: wall time
    wall[0] += 3.0
    assert clock.seconds(0.0) == pytest.approx(5.0)  # held at t = 0
    for k in range(1, 101):  # 1 s simulated in 0.1 s of wall (10x)
        wall[0] += 0.001
        t = clock.seconds(k * 0.01)
    assert t == pytest.approx(6.0)
    wall[0] += 0.5  # a pause shorter than hold_after_s
    assert clock.seconds(1.0) == pytest.approx(6.0)
    wall[0] += 0.6  # now held: the wall clock takes over
    assert clock.seconds(1.0) == pytest.approx(6.6)
    wall[0] += 1.0
    assert clock.seconds(1.0) == pytest.approx(7.6) and not clock.stepping()
    values = [clock.seconds(f) for f in (1.0, 0.5, 1.2, 1.2)]  # a flight time that went back is ignored
    assert values == sorted(values)
    v = clock.seconds(1.2, armed=True)  # armed, the plant not stepping: it stands still
    wall[0] += 5.0
    assert clock.seconds(1.2, armed=True) == pytest.approx(v)
    assert clock.seconds(1.3, armed=True) == pytest.approx(v + 0.1)


def test_time_boot_ms_runs_while_disarmed(two_links):
    loop, a, _ = two_links
    t0 = loop.telemetry.attitude().time_boot_ms
    time.sleep(0.05)
    assert loop.telemetry.attitude().time_boot_ms >= t0 + 40


# ------------------------------------------------------------------ DO_SET_SERVO, DO_REPOSITION


def test_do_set_servo_moves_the_span_on_servo_5_only(two_links):
    loop, a, _ = two_links
    v = loop.v
    assert command(a, loop, M.MAV_CMD_DO_SET_SERVO, 5, 1750) == M.MAV_RESULT_ACCEPTED
    assert v.xi_override == pytest.approx(pwm_to_span(1750)) == pytest.approx(0.75)
    for servo, pwm in (
        (2, 1600),
        (3, 1200),
        (1, 1500),
        (6, 1500),
        (5, 2500),
        (5, 999),
        (5, 1.01),
        (5, math.nan),
        (math.nan, 1500),
        (5.5, 1500),
        (5, math.inf),
    ):
        assert command(a, loop, M.MAV_CMD_DO_SET_SERVO, servo, pwm) == M.MAV_RESULT_DENIED, (servo, pwm)
        assert v.xi_override == pytest.approx(0.75)
    assert "DO_SET_SERVO: servo 2 is the elevator, driven by the autopilot" in a.texts()
    # MAVSDK's set_actuator sends its documented -1..1 unchanged: the same travel
    for value, xi in ((-1.0, 0.0), (0.0, 0.5), (0.5, 0.75), (1.0, 1.0)):
        assert command(a, loop, M.MAV_CMD_DO_SET_SERVO, 5, value) == M.MAV_RESULT_ACCEPTED
        assert v.xi_override == pytest.approx(xi)


def test_do_reposition_checks_everything_before_it_changes_mode(two_links):
    loop, a, _ = two_links
    v = loop.v
    assert v.mode == 12 and v.arm().ok
    lat, lon = round(47.41 * 1e7), round(8.5 * 1e7)
    change = M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    bad = [
        dict(frame=M.MAV_FRAME_GLOBAL_INT, p=(-1, change, 0, math.nan, lat, lon, 20000.0)),  # above ALT_MAX
        dict(frame=M.MAV_FRAME_GLOBAL_INT, p=(-1, change, 0, math.nan, 2**31 - 1, lon, 5050.0)),
        dict(frame=M.MAV_FRAME_LOCAL_NED, p=(-1, change, 0, math.nan, lat, lon, 5050.0)),
        dict(frame=M.MAV_FRAME_GLOBAL_INT, p=(-1, change, 0, math.nan, lat, lon, math.inf)),
        dict(frame=M.MAV_FRAME_GLOBAL_INT, p=(5.0, change, 0, math.nan, lat, lon, 5050.0)),  # below AIRSPEED_MIN
        dict(frame=M.MAV_FRAME_GLOBAL_INT, p=(-1, 0, 0, math.nan, lat, lon, 5050.0)),
    ]  # not GUIDED, no flag
    for case in bad:
        assert command(a, loop, M.MAV_CMD_DO_REPOSITION, *case["p"], frame=case["frame"]) == M.MAV_RESULT_DENIED
        assert v.mode == 12, case
    assert (
        command(
            a, loop, M.MAV_CMD_DO_REPOSITION, 45.0, change, 0, math.nan, lat, lon, 5050.0, frame=M.MAV_FRAME_GLOBAL_INT
        )
        == M.MAV_RESULT_ACCEPTED
    )
    assert v.mode == 15 and (v.target.airspeed_m_s, v.target.alt_m) == (45.0, 5050.0)
    assert v.distance_to_nav_point_m() == pytest.approx(0.01 * math.pi / 180 * 6378137.0, rel=1e-3)
    # in GUIDED no flag is needed; NaN altitude keeps it; relative altitude adds home; COMMAND_LONG in degrees
    assert (
        command(a, loop, M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, lat, lon, math.nan, frame=M.MAV_FRAME_GLOBAL_INT)
        == M.MAV_RESULT_ACCEPTED
        and v.target.alt_m == 5050.0
    )
    assert (
        command(
            a, loop, M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, lat, lon, 40.0, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        )
        == M.MAV_RESULT_ACCEPTED
    )
    assert v.target.alt_m == pytest.approx(5040.0)
    assert command(a, loop, M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 47.41, 8.5, 5020.0) == M.MAV_RESULT_ACCEPTED
    assert v.target.alt_m == 5020.0


# ------------------------------------------------------------------ missions and the GCS failsafe


def flown_mission(home_alt: float = 5000.0):
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=home_alt),
        MissionItem(1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=home_alt),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=0.05),
    ]


def fly_to_the_end(loop, t_us: int) -> int:
    link = loop.links[0]
    before = len(link.of("MISSION_ITEM_REACHED"))
    for _ in range(20):
        t_us += 10_000
        step(loop, t_us, RUN)
    reached = [m.seq for m in link.of("MISSION_ITEM_REACHED")[before:]]
    assert reached == [1, 2] and loop.v.mission_complete
    return t_us


def test_each_item_reached_carries_the_plants_time_and_the_vehicles(two_links):
    """MISSION_ITEM_REACHED, then the plant's simulated time (the truth log's clock) as SIM_TIME_S, then
    SYSTEM_TIME: what a ground station needs to mark the item on either clock."""
    loop, a, _ = two_links
    v = loop.v
    v.missions.replace(flown_mission())
    v.mission_replaced()
    assert v.set_mode(10).ok and v.arm().ok
    a.sent.clear()
    t_us = 0
    while not v.mission_complete and t_us < 1_000_000:
        t_us += 10_000
        step(loop, t_us, RUN)
    kinds = [
        m.get_type() for m in a.sent if m.get_type() in ("MISSION_ITEM_REACHED", "NAMED_VALUE_FLOAT", "SYSTEM_TIME")
    ]
    assert kinds == ["MISSION_ITEM_REACHED", "NAMED_VALUE_FLOAT", "SYSTEM_TIME"] * 2
    sim = [m for m in a.sent if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert {m.name for m in sim} == {"SIM_TIME_S"}
    reached_at = [t for seq, t in v.runner.reached]
    assert [m.value for m in sim] == pytest.approx(reached_at, abs=1e-4)  # float32 seconds


def test_a_ground_station_that_lost_an_announcement_can_ask_for_it_again(two_links):
    """REQUEST_MESSAGE for MISSION_ITEM_REACHED, param2 the item: the announcement once more, with the
    vehicle's clock at the event; DENIED for an item this run of the mission has not reached."""
    loop, a, b = two_links
    v = loop.v
    v.missions.replace(flown_mission())
    v.mission_replaced()
    reach = M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED
    assert command(a, loop, M.MAV_CMD_REQUEST_MESSAGE, reach, 1) == M.MAV_RESULT_DENIED  # no run yet
    assert v.set_mode(10).ok and v.arm().ok
    t_us = fly_to_the_end(loop, 0)
    announced = a.of("NAMED_VALUE_FLOAT")
    for k in range(1, 30):  # time goes on: the answer carries the event's clock, not the clock now
        step(loop, t_us + k * 10_000, RUN)
    assert loop.telemetry.system_time().time_boot_ms > announced[-1].time_boot_ms + 200
    for seq, first in ((1, announced[0]), (2, announced[1])):
        a.sent.clear(), b.sent.clear()
        assert command(a, loop, M.MAV_CMD_REQUEST_MESSAGE, reach, seq) == M.MAV_RESULT_ACCEPTED
        kinds = [m.get_type() for m in a.sent]
        assert kinds == ["COMMAND_ACK", "MISSION_ITEM_REACHED", "NAMED_VALUE_FLOAT"], kinds
        assert a.sent[1].seq == seq and not b.sent  # on the asking link only
        assert (a.sent[2].time_boot_ms, a.sent[2].value) == (first.time_boot_ms, first.value)
    a.sent.clear()
    for bad in (0, 3, 2.5, -1, math.nan, math.inf, 1e30):
        assert command(a, loop, M.MAV_CMD_REQUEST_MESSAGE, reach, bad) == M.MAV_RESULT_DENIED, bad
        assert not a.of("MISSION_ITEM_REACHED")
    assert "item 3 has not been reached in this run of the mission" in a.texts()
    v.missions.replace(flown_mission())  # a new mission: what the last run reached is no answer for it
    v.mission_replaced()
    assert command(a, loop, M.MAV_CMD_REQUEST_MESSAGE, reach, 1) == M.MAV_RESULT_DENIED


def test_arming_in_lockstep_says_the_flight_runs_faster_than_real_time(two_links):
    from autopilot.gcs.commands import LOCKSTEP_NOTICE

    loop, a, _ = two_links
    loop.v.set_mode(15)
    assert command(a, loop, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert LOCKSTEP_NOTICE in a.texts()


def test_a_completed_mission_restarts_when_auto_is_entered_again(two_links):
    loop, a, _ = two_links
    v = loop.v
    v.missions.replace(flown_mission())
    v.mission_replaced()
    assert v.set_mode(10).ok and v.arm().ok
    t = fly_to_the_end(loop, 0)
    assert loop.telemetry.mission_current().mission_state == M.MISSION_STATE_COMPLETE
    assert v.set_mode(12).ok and v.set_mode(10).ok  # AUTO again: from item 1
    assert v.runner.current == 1 and not v.mission_complete
    t = fly_to_the_end(loop, t)
    # disarmed, cleared, uploaded again: item 1 first
    assert v.disarm(force=True).ok
    a.feed(loop, M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert v.mission_current == 1
    v.missions.replace(flown_mission())
    v.mission_replaced()
    assert v.arm().ok and v.runner.current == 1
    fly_to_the_end(loop, t)


def test_a_mission_left_half_way_resumes_unless_mis_restart(two_links):
    loop, a, _ = two_links
    v = loop.v
    items = flown_mission()[:2] + [MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=600.0)]
    v.missions.replace(items)
    v.mission_replaced()
    assert v.set_mode(10).ok and v.arm().ok
    for k in range(1, 5):
        step(loop, k * 10_000, RUN)
    assert v.runner.current == 2
    assert v.set_mode(12).ok and v.set_mode(10).ok
    assert v.runner.current == 2  # resumed, as ArduPlane does
    v.params.set("MIS_RESTART", 1)
    assert v.set_mode(12).ok and v.set_mode(10).ok
    assert v.runner.current == 1
    assert v.set_mode(12).ok and v.set_mission_current(2).ok  # an item chosen wins over MIS_RESTART
    assert v.set_mode(10).ok and v.runner.current == 2
    assert v.set_mode(12).ok and v.mission_start(2).ok and v.runner.current == 2


def test_gcs_failsafe_is_off_by_default_and_needs_a_heard_gcs(two_links):
    loop, a, _ = two_links
    v = loop.v
    assert v.params.get("FS_GCS_ENABL") == 0
    assert v.set_mode(15).ok and v.arm().ok
    now = time.monotonic()
    v.check_failsafes(now + 60.0, now)  # heard, then a minute of silence
    assert v.mode == 15 and not v.gcs_failsafe
    v.params.set("FS_GCS_ENABL", 1)
    v.check_failsafes(now + 60.0, None)  # never heard: nothing to lose
    assert v.mode == 15 and not v.gcs_failsafe
    v.check_failsafes(now + 60.0, now)
    assert v.mode == 11 and v.gcs_failsafe


def test_hostile_frames_of_the_new_commands_change_nothing(two_links):
    """DO_SET_SERVO, DO_REPOSITION and GET_MESSAGE_INTERVAL as the fuzz generator builds them."""
    from gcs_tools.bench.hostile import HostileGcs

    loop, a, _ = two_links
    v = loop.v
    assert v.set_mode(15).ok and v.arm().ok
    target, xi = v.target, v.xi_override
    rates = dict(loop.schedules.for_link(a).interval_s)
    hostile = HostileGcs(seed=4)
    sent = 0
    while sent < 3000:
        kind = ("COMMAND_LONG", "COMMAND_INT")[sent % 2]
        msg = hostile.message(kind)
        if msg.command not in (M.MAV_CMD_DO_SET_SERVO, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_GET_MESSAGE_INTERVAL):
            continue
        data = hostile._pack(msg)
        for parsed in a.parse(data):
            loop._handle_gcs(a, parsed)
        sent += 1
    assert loop.faults.as_dict() == {}
    assert (v.mode, v.armed, v.target, v.xi_override) == (15, True, target, xi)
    assert loop.schedules.for_link(a).interval_s == rates
