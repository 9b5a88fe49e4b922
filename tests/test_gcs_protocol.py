"""The autopilot as a MAVLink vehicle, driven over loopback by a pymavlink ground station."""

import math
import time

import pytest
from conftest import PATIENCE_S
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.params import SPECS
from morph_core.mission_item import MissionItem

pytestmark = pytest.mark.process

REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def home_item(lat=47.397742, lon=8.545594, alt=4990.0):
    return MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, x=round(lat * 1e7), y=round(lon * 1e7), z=alt)


def test_heartbeat_with_ardupilot_identity(plant_process, tmp_path):
    from gcs_tools.client.gcs_client import GcsClient
    from gcs_tools.sitl.launch import AutopilotProcess

    plant = plant_process()
    with (
        GcsClient("udpin:127.0.0.1:0") as g,
        AutopilotProcess(plant.port, tmp_path, "--no-default-gcs", "--gcs", f"udpout:127.0.0.1:{g.local_port}"),
    ):
        hb = g.wait_heartbeat(PATIENCE_S)  # at 1 Hz once started; the start itself is the machine's
    assert hb.type == M.MAV_TYPE_FIXED_WING and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == 12 and hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_udpin_and_tcpin_links(plant_process, tmp_path):
    from pymavlink import mavutil

    from gcs_tools.client.gcs_client import GcsClient
    from gcs_tools.sitl.launch import AutopilotProcess

    plant = plant_process()
    with AutopilotProcess(
        plant.port, tmp_path, "--no-default-gcs", "--gcs", "udpin:127.0.0.1:0", "--gcs", "tcpin:127.0.0.1:0"
    ) as ap:
        with GcsClient(f"udpout:127.0.0.1:{ap.listening_port(0)}") as g:
            g.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert g.wait_heartbeat(PATIENCE_S).autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert g.param_get("LQR_XI").value == pytest.approx(0.2)
        tcp = mavutil.mavlink_connection(f"tcp:127.0.0.1:{ap.listening_port(1)}", source_system=254)
        try:
            assert tcp.recv_match(type="HEARTBEAT", blocking=True, timeout=PATIENCE_S) is not None
        finally:
            tcp.close()


def test_full_parameter_list(sitl):
    params = sitl().client.param_list()
    assert len(params) == len(SPECS)
    assert sorted(p.index for p in params.values()) == list(range(len(SPECS)))
    assert all(p.count == len(SPECS) for p in params.values())
    assert params["LQR_Q_Q"].value == 30000.0
    assert params["CTRL_TYPE"].type == M.MAV_PARAM_TYPE_INT32


def test_param_set_read_back_and_survive_restart(sitl):
    s = sitl()
    assert s.client.param_set("LQR_Q_V", 250.0).value == 250.0
    assert s.client.param_set("FS_GCS_ENABL", 0).value == 0.0  # an integer, C-cast encoding
    assert s.client.param_get("LQR_Q_V").value == 250.0
    s.restart_autopilot()
    s.client.wait_heartbeat(5.0)
    assert s.client.param_get("LQR_Q_V").value == 250.0
    assert s.client.param_get("FS_GCS_ENABL").value == 0.0


@pytest.mark.parametrize("name, bad", [("LQR_XI", 1.5), ("ELEV_LIMIT", 2.0), ("CTRL_TYPE", 9), ("LQR_R_THR", math.nan)])
def test_out_of_range_set_answers_the_unchanged_value(sitl, name, bad):
    s = sitl()
    before = s.client.param_get(name).value
    assert s.client.param_set(name, bad).value == before
    assert s.client.param_get(name).value == before


def mission():
    return [
        home_item(),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=45.0, param3=-1),
        MissionItem(2, REL, M.MAV_CMD_NAV_WAYPOINT, param1=0.0, z=50.0),
        MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=10.0),
    ]


def test_mission_round_trip_and_clear(sitl):
    g = sitl().client
    g.mission_upload(mission())
    assert g.mission_download() == mission()
    g.mission_clear()
    assert g.mission_download() == []


def test_legacy_mission_item_accepted(sitl):
    """A GCS that answers MISSION_REQUEST_INT with MISSION_ITEM (float lat/lon) still uploads."""
    g = sitl().client
    items = mission()
    g.mav.mission_count_send(1, 1, len(items), 0)
    while True:
        req = g.recv(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), PATIENCE_S)
        assert req is not None
        if req.get_type() == "MISSION_ACK":
            assert req.type == M.MAV_MISSION_ACCEPTED
            break
        g._send_item(items[req.seq], legacy=True)
    got = g.mission_download()
    # MISSION_ITEM carries lat/lon as float32 degrees: ~1e-6 deg resolution at 47 deg
    assert [(i.command, i.frame, i.z, i.param1, i.param2) for i in got] == [
        (i.command, i.frame, i.z, i.param1, i.param2) for i in items
    ]
    assert all(abs(a.x - b.x) <= 40 and abs(a.y - b.y) <= 40 for a, b in zip(got, items))


def test_unknown_command_is_unsupported_and_nan_params_are_tolerated(sitl):
    g = sitl().client
    assert g.command(31999, 1.0) == M.MAV_RESULT_UNSUPPORTED
    # every unused param NaN (the client's default)
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_DO_CHANGE_SPEED, math.nan, 42.0) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_DO_CHANGE_SPEED, 0, math.nan) == M.MAV_RESULT_ACCEPTED  # NaN speed: no change
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, math.nan) == M.MAV_RESULT_DENIED


def test_autopilot_version_timesync_and_ftp_nak(sitl):
    g = sitl().client
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    av = g.recv("AUTOPILOT_VERSION", PATIENCE_S)
    for cap in (
        M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    ):
        assert av.capabilities & cap
    assert not av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    g.mav.timesync_send(0, 123456789)
    ts = g.recv("TIMESYNC", 2.0, cond=lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 != 0
    payload = [0] * 251
    payload[3] = 4  # OpenFileRO
    g.mav.file_transfer_protocol_send(0, 1, 1, payload)
    nak = g.recv("FILE_TRANSFER_PROTOCOL", PATIENCE_S)
    assert nak.payload[3] == 129 and nak.payload[5] == 4


def test_set_message_interval_changes_the_rate(sitl):
    g = sitl().client
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, 20000) == M.MAV_RESULT_ACCEPTED
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 1.0:
        if g.recv("VFR_HUD", 0.5) is not None:
            n += 1
    assert n >= 30  # 50 Hz asked; loopback loses nothing
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1) == M.MAV_RESULT_ACCEPTED
    time.sleep(0.3)
    g.conn.port.setblocking(False)
    while g.recv("VFR_HUD", 0.05) is not None:
        pass
    assert g.recv("VFR_HUD", 1.0) is None


def test_arming_refused_without_plant_data(tmp_path):
    from gcs_tools.client.gcs_client import GcsClient, GcsError
    from gcs_tools.sitl.launch import AutopilotProcess

    with (
        GcsClient("udpin:127.0.0.1:0") as g,
        AutopilotProcess(9, tmp_path, "--no-default-gcs", "--gcs", f"udpout:127.0.0.1:{g.local_port}"),
    ):
        g.wait_heartbeat(5.0)
        with pytest.raises(GcsError, match="no plant data"):
            g.arm()


def test_arming_refused_without_trim(sitl):
    g = sitl().client
    g.param_set("AIRSPEED_MIN", 20.0)
    g.set_mode("GUIDED")
    assert g.command(M.MAV_CMD_DO_CHANGE_SPEED, 0, 21.0) == M.MAV_RESULT_ACCEPTED
    from gcs_tools.client.gcs_client import GcsError

    with pytest.raises(GcsError, match="no trim"):
        g.arm()


def wait_reached(g, seqs, timeout_s):
    reached = set()
    deadline = time.monotonic() + timeout_s
    while reached != set(seqs) and time.monotonic() < deadline:
        m = g.recv("MISSION_ITEM_REACHED", 1.0)
        if m is not None:
            reached.add(m.seq)
    return reached


def test_auto_mission_changes_altitude_and_airspeed(sitl):
    s = sitl(plant_args=("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "4990"))
    g = s.client
    g.mission_upload(mission())
    g.set_mode("AUTO")
    g.arm()
    assert wait_reached(g, [1, 2, 3], 60.0) == {1, 2, 3}
    hud = g.recv("VFR_HUD", PATIENCE_S)
    assert hud.alt == pytest.approx(4990.0 + 50.0, abs=5.0)  # home altitude + 50 m
    assert hud.airspeed == pytest.approx(45.0, abs=1.0)
    g.recv("STATUSTEXT", 1.0)
    assert any("Mission complete" in t for t in g.statustexts), g.statustexts


def test_manual_mode_passes_sticks_to_the_surfaces(sitl):
    s = sitl(plant_args=("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000"))
    g = s.client
    g.set_mode("MANUAL")
    g.arm()
    for _ in range(5):
        g.mav.manual_control_send(1, 250, 0, 800, 0, 0)  # x = 250: pitch stick, z = 800: throttle
        g.recv("NO_SUCH_MESSAGE", 0.1)
    servo = g.recv("SERVO_OUTPUT_RAW", 2.0, cond=lambda m: m.servo3_raw == 1800)
    assert servo is not None, "throttle stick did not reach servo3"
    assert servo.servo2_raw == 1500 + 125  # stick forward: nose-down (+) elevator, 1/4 scale
    g.mav.rc_channels_override_send(1, 1, 0, 1900, 1100, 0, 0, 0, 0, 0)
    servo = g.recv("SERVO_OUTPUT_RAW", 2.0, cond=lambda m: m.servo3_raw == 1100)
    assert servo is not None and servo.servo2_raw == 1900


def test_system_id_is_settable_and_commands_for_others_are_ignored(plant_process, tmp_path):
    """--sysid N: the vehicle speaks as system N and ignores commands aimed at system 1."""
    from gcs_tools.client.gcs_client import GcsClient
    from gcs_tools.sitl.launch import AutopilotProcess

    plant = plant_process()
    with (
        GcsClient("udpin:127.0.0.1:0", target_system=7) as g,
        AutopilotProcess(
            plant.port, tmp_path, "--no-default-gcs", "--gcs", f"udpout:127.0.0.1:{g.local_port}", "--sysid", "7"
        ),
    ):
        hb = g.wait_heartbeat(PATIENCE_S)
        assert hb.get_srcSystem() == 7
        g.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0, 0, 0, 0, 0)
        assert g.recv("COMMAND_ACK", 1.0) is None
        g.set_mode("GUIDED")
        assert g.recv("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 15) is not None


def test_bad_system_id_is_refused_in_one_line(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "autopilot.cli", "--sysid", "300", "--state-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "system id" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------ what ground stations see (per link, ACKs, clock)

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")


def count(g, kind: str, seconds: float) -> int:
    n, deadline = 0, time.monotonic() + seconds
    while time.monotonic() < deadline:
        if g.recv(kind, deadline - time.monotonic()) is not None:
            n += 1
    return n


def test_stream_rates_are_per_link(sitl):
    """One ground station stops ATTITUDE on its link; the other link keeps its 10 Hz."""
    from gcs_tools.client.gcs_client import GcsClient

    s = sitl("--gcs", "udpin:127.0.0.1:0")
    g = s.client
    with GcsClient(f"udpout:127.0.0.1:{s.autopilot.listening_port()}") as other:
        other.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        other.wait_heartbeat(PATIENCE_S)
        assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1) == M.MAV_RESULT_ACCEPTED
        g.recv("NO_SUCH_MESSAGE", 0.3)  # what was already on the way
        assert count(g, "ATTITUDE", 1.0) == 0
        assert count(other, "ATTITUDE", 1.0) >= 7  # 10 Hz asked; loopback loses nothing
        assert other.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE) == M.MAV_RESULT_ACCEPTED
        assert other.recv("MESSAGE_INTERVAL", PATIENCE_S).interval_us == 100_000
        assert g.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE) == M.MAV_RESULT_ACCEPTED
        assert g.recv("MESSAGE_INTERVAL", PATIENCE_S).interval_us == -1


def test_set_mode_message_is_acknowledged(sitl):
    g = sitl().client
    g.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)
    ack = g.recv("COMMAND_ACK", 2.0, cond=lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert g.recv("HEARTBEAT", 3.0, cond=lambda m: m.custom_mode == 15) is not None
    g.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
    ack = g.recv("COMMAND_ACK", 2.0, cond=lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
    assert ack is not None and ack.result == M.MAV_RESULT_DENIED
    assert g.wait_statustext("unknown mode 99", PATIENCE_S)


def test_time_boot_ms_runs_while_disarmed(sitl):
    """The lockstep plant is held until the first arm; the vehicle's clock still runs."""
    g = sitl(plant_args=TRIMMED).client
    first = g.recv("ATTITUDE", PATIENCE_S).time_boot_ms
    time.sleep(1.0)
    later = g.recv("ATTITUDE", 2.0, cond=lambda m: m.time_boot_ms > first + 500)
    assert later is not None, "time_boot_ms stood still"
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME) == M.MAV_RESULT_ACCEPTED
    st = g.recv("SYSTEM_TIME", PATIENCE_S)
    assert st is not None and st.time_boot_ms >= later.time_boot_ms


def test_flight_time_counts_from_the_arming(sitl):
    """The boot clock ran on the wall clock while the plant was held; a client arming the vehicle gets
    the boot time of the arming (SYSTEM_TIME ahead of the ACK), and from it the simulated flight time:
    a plant stopping after 150 steps leaves the vehicle's clock at 1.5 s of flight."""
    g = sitl(plant_args=(*TRIMMED, "--max-steps", "150")).client
    held = g.recv("ATTITUDE", 2.0, cond=lambda m: m.time_boot_ms > 1500)
    assert held is not None
    g.set_mode("MANUAL")
    g.arm()
    assert g.armed_boot_s is not None and g.armed_boot_s >= held.time_boot_ms / 1000.0
    deadline = time.monotonic() + 10.0
    last = None
    while time.monotonic() < deadline:
        m = g.recv("ATTITUDE", 1.0)
        if m is None:
            break  # the plant has stopped: the clock stands
        if last is not None and m.time_boot_ms == last.time_boot_ms and g.flight_time_s(m.time_boot_ms) > 1.0:
            break
        last = m
    assert last is not None
    assert g.flight_time_s(last.time_boot_ms) == pytest.approx(1.5, abs=0.015)


def test_long_statustext_arrives_whole_in_chunks(sitl):
    from gcs_tools.client.gcs_client import GcsError

    s = sitl(plant_args=TRIMMED)
    g = s.client
    g.arm()
    with pytest.raises(GcsError, match=r"disarm refused: the vehicle is flying; give --force"):
        g.disarm()
    assert "Disarm refused in flight (force with param2 = 21196)" in g.statustexts  # 52 characters, whole


def short_mission():
    return [
        home_item(alt=5000.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=42.0, param3=-1),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=3.0),
    ]


def test_a_completed_mission_flies_again(sitl):
    """Entering AUTO again restarts a completed mission, also after a clear and a new upload."""
    g = sitl(plant_args=TRIMMED).client
    g.mission_upload(short_mission())
    g.set_mode("AUTO")
    g.arm()
    assert wait_reached(g, [1, 2], 60.0) == {1, 2}
    assert g.recv("MISSION_CURRENT", 3.0, cond=lambda m: m.mission_state == M.MISSION_STATE_COMPLETE)
    g.set_mode("LOITER")
    g.set_mode("AUTO")
    assert wait_reached(g, [1, 2], 60.0) == {1, 2}
    g.set_mode("LOITER")
    g.mission_clear()
    g.mission_upload(short_mission())
    g.set_mode("AUTO")
    assert wait_reached(g, [1, 2], 60.0) == {1, 2}


def test_one_shot_commands_do_not_trip_the_gcs_failsafe(sitl):
    """arm and mode AUTO from a ground station that then goes away: the mission goes on (FS_GCS_ENABL 0)."""
    from gcs_tools.client.gcs_client import GcsClient

    s = sitl("--gcs", "udpin:127.0.0.1:0", plant_args=TRIMMED)
    g = s.client
    g._next_heartbeat = float("inf")  # the observer never sends a heartbeat
    items = short_mission()[:2] + [MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=900.0)]
    g.mission_upload(items)
    with GcsClient(f"udpout:127.0.0.1:{s.autopilot.listening_port()}") as once:
        once.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        once.wait_heartbeat(PATIENCE_S)
        once.arm()
        once.set_mode("AUTO")
    g.param_set("FS_GCS_TIMEOUT", 1.0)
    g.recv("NO_SUCH_MESSAGE", 3.0)
    hb = g.recv("HEARTBEAT", 2.0)
    assert hb.custom_mode == 10 and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert not any("GCS link lost" in t for t in g.statustexts)
