"""A client that never reports what did not happen, against live processes: the autopilot killed under
``watch``, ``fly`` and the Python API is reported lost within 3 s; a refused target fails the upload (our
client and MAVProxy); a signing vehicle is named as the problem; the exit codes of refusals and bad input."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from conftest import PATIENCE_S
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs_tools.bench.reliability import gcs_cli, until_line
from gcs_tools.cli import main
from gcs_tools.client.missionfile import save_mission
from morph_core.mission_item import MissionItem

pytestmark = pytest.mark.process

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
LOST_WITHIN_S = 3.0


def mission(speed_m_s: float = 45.0, loiter_s: float = 5.0, climb_m: float = 30.0) -> list[MissionItem]:
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, x=473977420, y=85455940, z=5000.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=speed_m_s, param3=-1),
        MissionItem(2, REL, M.MAV_CMD_NAV_WAYPOINT, z=climb_m),
        MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=loiter_s),
    ]


@pytest.fixture
def vehicle(sitl):
    s = sitl("--gcs", "udpin:127.0.0.1:0", plant_args=TRIMMED)
    return s, ["--connect", f"udpout:127.0.0.1:{s.autopilot.listening_port()}", "--timeout", "5"]


def killed_and_reported(s, proc: subprocess.Popen) -> tuple[float, int, str]:
    """Kill the autopilot now; (seconds until ``proc`` exited, its exit code, its stderr)."""
    s.autopilot.proc.kill()
    t_kill = time.monotonic()
    try:
        code = proc.wait(20.0)
    finally:
        proc.kill()
    return time.monotonic() - t_kill, code, proc.stderr.read()


# ------------------------------------------------------------------ the vehicle gone


def test_watch_says_the_vehicle_is_lost_and_exits_1(vehicle):
    s, cli = vehicle
    proc = gcs_cli(*cli, "watch", "--rate", "5")
    try:
        assert until_line(proc, "LOITER", PATIENCE_S)  # it shows the vehicle live
        waited, code, err = killed_and_reported(s, proc)
    finally:
        proc.kill()
    assert code == 1 and "vehicle lost: nothing heard from system 1" in err, err
    assert len(err.strip().splitlines()) == 1, err
    # how soon is the client's rule (test_the_lost_rule_fires_at_3_s_of_silence): here a loaded machine may
    # delay the process that applies it, so only its being applied is judged, not the wall time it took
    assert waited < PATIENCE_S, f"reported {waited:.1f} s after the kill"


def test_fly_says_the_vehicle_is_lost_with_what_was_flown(vehicle, tmp_path):
    s, cli = vehicle
    path = save_mission(mission(loiter_s=3000.0), tmp_path / "long.waypoints")
    proc = gcs_cli(*cli, "fly", str(path), "--json", str(tmp_path / "summary.json"))
    try:
        assert until_line(proc, "reached item 2", PATIENCE_S)
        waited, code, err = killed_and_reported(s, proc)
    finally:
        proc.kill()
    assert code == 1 and "fly: vehicle lost" in err, err
    assert waited < PATIENCE_S, f"reported {waited:.1f} s after the kill"  # how soon: the rule's own test
    import json

    doc = json.loads((tmp_path / "summary.json").read_text())
    assert [r["seq"] for r in doc["reached"]] == [1, 2] and doc["missing"] == [3] and "lost" in doc["failure"]


class LostAnnouncements:
    """A link that loses exactly what would make ``fly`` report a skip or a miss that did not happen:
    item 1's MISSION_ITEM_REACHED, item 2's SIM_TIME_S, and item 3's (the last) MISSION_ITEM_REACHED, each the
    first time it is sent. Told apart by the item in the message, not by its place among the link's messages:
    an answer to ``fly``'s question about item 1 may come before item 2 is reached, or after."""

    def __init__(self):
        self.seen: set[int] = set()  # items whose first MISSION_ITEM_REACHED went by
        self.clock_of: int | None = None  # the item whose announcement the next SIM_TIME_S belongs to
        self.dropped: list[str] = []
        self._codec = M.MAVLink(None)

    def __call__(self, data: bytes, toward_vehicle: bool):
        from gcs_tools.bench.impair import DROP

        if toward_vehicle:
            return None
        try:
            msg = self._codec.decode(bytearray(data))
        except M.MAVError:
            return None
        kind = msg.get_msgId()
        if kind == M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED:
            item = msg.seq
            first = item not in self.seen
            self.seen.add(item)
            self.clock_of = item if first else None
            if first and item in (1, 3):
                self.dropped.append(f"MISSION_ITEM_REACHED {item}")
                return DROP
        elif kind == M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            item, self.clock_of = self.clock_of, None
            if item == 2:
                self.dropped.append("SIM_TIME_S 2")
                return DROP
        return None


def test_announcements_the_link_lost_are_asked_for_and_reported_at_their_own_times(sitl):
    """Not a skip, not a miss: ``fly`` asks the vehicle about every item it is past and has not heard
    reached, and about one heard without its clocks, and reports each at the time the vehicle reached it."""
    from gcs_tools.bench.impair import ImpairedLink, Impairment
    from gcs_tools.client.fly import fly_mission
    from gcs_tools.client.gcs_client import GcsClient

    s = sitl("--gcs", "udpin:127.0.0.1:0", plant_args=TRIMMED)
    rule, lines = LostAnnouncements(), []
    with (
        ImpairedLink(s.autopilot.listening_port(), Impairment(seed=1), rule=rule) as radio,
        GcsClient(f"udpout:127.0.0.1:{radio.port}") as g,
    ):
        g.wait_ready(10.0)
        summary = fly_mission(g, mission(loiter_s=2.0), timeout_s=120.0, log=lines.append)
    assert rule.dropped == ["MISSION_ITEM_REACHED 1", "SIM_TIME_S 2", "MISSION_ITEM_REACHED 3"]
    assert summary.failure is None and summary.missing == [], (summary.failure, lines)
    assert [r["seq"] for r in summary.reached] == [1, 2, 3], lines
    assert sum("asked again" in line for line in lines) == 3, lines
    for r in summary.reached:  # the vehicle's own record, on a link that lost nothing
        truth = s.client.reached_again(r["seq"])
        assert truth is not None
        assert r["truth_time_s"] == truth.sim_s
        assert r["flight_time_s"] == pytest.approx(truth.boot_s - summary.flight_epoch_s, abs=1e-9)


def test_the_api_raises_vehicle_lost():
    from gcs_tools import Sitl
    from gcs_tools.client.gcs_client import VehicleLost

    with Sitl(plant_args=list(TRIMMED)) as sitl:
        sitl.client.set_mode("GUIDED")
        sitl.client.arm()
        sitl.stack.autopilot.proc.kill()
        t0 = time.monotonic()
        with pytest.raises(VehicleLost, match="vehicle lost"):
            while time.monotonic() - t0 < PATIENCE_S:
                sitl.client.recv("ATTITUDE", 0.5)
        summary = None
        with pytest.raises(VehicleLost):
            summary = sitl.fly_mission(mission())  # a request to a lost vehicle fails at once
        assert summary is None


def test_the_vehicle_clock_is_asked_again_when_its_answer_is_lost(monkeypatch):
    """After an ACK, the SYSTEM_TIME it promised can still be lost: asked again, not a failure (a lossy link's
    arming); none in any attempt is one."""
    from gcs_tools.client.gcs_client import GcsClient, GcsFailed

    asked: list[int] = []
    answers = [None, None, M.MAVLink_system_time_message(0, 4250)]
    with GcsClient("udpin:127.0.0.1:0") as g:
        monkeypatch.setattr(g, "command", lambda *a, **k: asked.append(a[1]) or M.MAV_RESULT_ACCEPTED)
        monkeypatch.setattr(g, "recv", lambda kind, timeout_s: answers.pop(0) if answers else None)
        assert g.boot_time_s() == 4.25
        assert asked == [M.MAVLINK_MSG_ID_SYSTEM_TIME] * 3
        with pytest.raises(GcsFailed, match="accepted 2 request"):
            g.boot_time_s(attempts=2)


def test_the_lost_rule_fires_at_3_s_of_silence(monkeypatch):
    """The client's rule on its own clock: silent for just under 3 s is alive, 3 s is lost, and so is a
    vehicle whose other messages come but whose heartbeats stopped 3 s ago."""
    from gcs_tools.client import gcs_client
    from gcs_tools.client.gcs_client import GcsClient, VehicleLost

    now = [1000.0]
    monkeypatch.setattr(gcs_client.time, "monotonic", lambda: now[0])
    with GcsClient("udpin:127.0.0.1:0", lost_after_s=LOST_WITHIN_S) as g:
        g.heard_s = g.heartbeat_s = 1000.0
        now[0] = 1000.0 + LOST_WITHIN_S - 0.01
        g.check_alive()
        now[0] = 1000.0 + LOST_WITHIN_S
        with pytest.raises(VehicleLost, match=r"nothing heard from .* for 3\.0 s"):
            g.check_alive()
        g.heard_s = now[0]  # telemetry comes, heartbeats do not
        with pytest.raises(VehicleLost, match=r"no heartbeat from .* for 3\.0 s"):
            g.check_alive()


def test_status_names_the_state_and_rounds_what_float32_carries(vehicle, capsys):
    s, cli = vehicle
    assert main([*cli, "status"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"system_status: STANDBY$", out, re.M), out
    assert re.search(r"alt_m: 5000\.0$", out, re.M), out  # not 4999.99951171875


def test_status_and_watch_say_when_telemetry_stops_though_heartbeats_come(vehicle, capsys, monkeypatch):
    """Streams switched off on the CLI's own link (rates are per link): heartbeats go on, values do not."""
    from gcs_tools.client import commands

    s, cli = vehicle
    connect = commands.client

    def quiet(args):
        g = connect(args)
        for msg_id in (M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_ATTITUDE):
            assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == M.MAV_RESULT_ACCEPTED
        g.recv("NO_SUCH_MESSAGE", 0.5)  # what was on the way before
        return g

    monkeypatch.setattr(commands, "client", quiet)
    assert main([*cli, "status"]) == 1
    assert "telemetry stale: no VFR_HUD from system 1 within 2 s" in capsys.readouterr().err
    t0 = time.monotonic()
    assert main([*cli, "watch"]) == 1
    assert "telemetry stale: no VFR_HUD" in capsys.readouterr().err and time.monotonic() - t0 < 10.0


# ------------------------------------------------------------------ refusals


def test_a_refused_target_fails_the_upload_and_fly_with_the_vehicles_reason(vehicle, tmp_path, capsys):
    s, cli = vehicle
    path = save_mission(mission(speed_m_s=500.0), tmp_path / "fast.waypoints")
    assert main([*cli, "mission", "upload", str(path)]) == 1
    err = capsys.readouterr().err
    assert "mission upload refused: MAV_MISSION_INVALID_PARAM2" in err, err
    assert "airspeed 500 m/s outside AIRSPEED_MIN..AIRSPEED_MAX" in err, err
    assert main([*cli, "fly", str(path)]) == 1
    out, err = capsys.readouterr()
    assert "airspeed 500 m/s" in err and "armed" not in out, "fly went on after a refused upload"
    high = save_mission(mission(climb_m=5000.0), tmp_path / "high.waypoints")  # 10 km: above ALT_MAX
    assert main([*cli, "mission", "upload", str(high)]) == 1
    assert "INVALID_PARAM7" in capsys.readouterr().err
    assert s.client.mission_download() == [], "a refused upload changed the stored mission"


def test_limits_lowered_after_the_upload_end_fly_with_the_vehicles_reason(vehicle, tmp_path, capsys):
    """The limits can change once a mission is up: fly uploads again (refused there), and a target met in
    flight under lowered limits is refused by the vehicle, which fly ends on with the vehicle's own words."""
    s, cli = vehicle
    items = mission(climb_m=300.0)[:3] + [
        MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=60.0, param3=-1),
        MissionItem(4, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=30.0),
    ]
    path = save_mission(items, tmp_path / "m.waypoints")
    assert s.client.param_set("AIRSPEED_MAX", 50.0).value == 50.0
    assert main([*cli, "fly", str(path)]) == 1
    err = capsys.readouterr().err
    assert "mission upload refused" in err and "airspeed 60 m/s" in err, err
    assert s.client.param_set("AIRSPEED_MAX", 70.0).value == 70.0
    proc = gcs_cli(*cli, "fly", str(path))
    try:
        assert until_line(proc, "armed in AUTO", PATIENCE_S)
        s.client.param_set("AIRSPEED_MAX", 50.0)  # during the climb: item 3's 60 m/s is met under it
        code = proc.wait(60.0)
        err = proc.stderr.read()
    finally:
        proc.kill()
    assert code == 1, err
    assert "refused a target of the mission: mission target refused: airspeed 60 m/s" in err, err


def test_exit_codes_refused_is_1_bad_input_is_2(vehicle, capsys):
    s, cli = vehicle
    assert main([*cli, "params", "set", "LQR_XI", "3"]) == 1  # the vehicle kept its value
    assert main([*cli, "mode", "AUTO"]) == 1  # no mission: refused
    assert "mode AUTO refused: MAV_RESULT_DENIED: AUTO needs a mission" in capsys.readouterr().err
    assert main([*cli, "arm"]) == 0
    assert main([*cli, "disarm"]) == 1  # in flight
    assert "disarm refused: the vehicle is flying; give --force to disarm in flight" in capsys.readouterr().err
    assert main([*cli, "mode", "FLYING"]) == 2  # not a mode
    assert main([*cli, "params", "set", "LQR_XI", "x"]) == 2
    assert main(["--connect", "udpin:127.0.0.1:0", "--timeout", "0.5", "status"]) == 2  # nobody there
    assert main([*cli, "disarm", "--force"]) == 0


def test_a_signing_vehicle_is_named_as_the_problem_at_once(sitl, tmp_path, capsys):
    from morph_core.signing import write_key_file

    key = tmp_path / "gcs.key"
    write_key_file(key, bytes(range(32)))
    s = sitl("--gcs", "udpin:127.0.0.1:0", "--signing-key", str(key), connect=False, plant_args=TRIMMED)
    cli = ["--connect", f"udpout:127.0.0.1:{s.autopilot.listening_port()}", "--timeout", "5"]
    for argv in (["arm"], ["params", "get", "LQR_Q_H"], ["mission", "clear"]):
        t0 = time.monotonic()
        assert main([*cli, *argv]) == 2
        err = capsys.readouterr().err
        assert "the vehicle signs its frames: give --signing-key FILE" in err, err
        assert time.monotonic() - t0 < 4.0, f"{argv}: waited {time.monotonic() - t0:.1f} s to say it"
    assert main([*cli, "status"]) == 0, "reading telemetry needs no key"
    other = tmp_path / "other.key"
    write_key_file(other, bytes(range(1, 33)))
    assert main([*cli, "--signing-key", str(other), "--timeout", "2", "status"]) == 2
    assert "signed with another key than --signing-key gives" in capsys.readouterr().err
    assert main([*cli, "--signing-key", str(key), "params", "get", "LQR_Q_H"]) == 0


# ------------------------------------------------------------------ through MAVProxy


def test_mavproxy_is_told_a_refused_item_at_upload(sitl, tmp_path):
    from test_third_party_gcs import MAVPROXY, MavProxy

    if not MAVPROXY.exists():
        pytest.skip("MAVProxy is not installed")
    s = sitl("--gcs", "udpin:127.0.0.1:0", plant_args=TRIMMED)
    work = tmp_path / "mp"
    work.mkdir()
    mp = MavProxy(s.autopilot.listening_port(), work)
    try:
        mp.expect(r"Detected vehicle 1:1", timeout_s=10.0)
        path = save_mission(mission(speed_m_s=500.0), tmp_path / "fast.waypoints")
        mark = mp.send(f"wp load {path}")
        mp.expect(r"Got MISSION_ACK: TYPE_MISSION: INVALID_PARAM2", mark, timeout_s=10.0)
        mp.expect(r"AP: Mission item 1 refused: airspeed 500 m/s outside AIRSPEED_MIN\.\.AIRSPEED_MAX", mark)
        assert s.client.mission_download() == []
        assert "fence breach" not in mp.output
    finally:
        mp.close()


# ------------------------------------------------------------------ Ctrl-C and the run file


def test_ctrl_c_in_fly_says_the_vehicle_flies_on(vehicle, tmp_path):
    s, cli = vehicle
    path = save_mission(mission(loiter_s=3000.0), tmp_path / "long.waypoints")
    proc = gcs_cli(*cli, "fly", str(path))
    try:
        assert until_line(proc, "armed in AUTO", PATIENCE_S)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(PATIENCE_S)
        err = proc.stderr.read()
    finally:
        proc.kill()
    assert code == 130 and "the vehicle flies on, armed in AUTO" in err and "mode LOITER" in err, err
    hb = s.client.recv(
        "HEARTBEAT", PATIENCE_S, cond=lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    )  # past old ones
    assert hb is not None and hb.custom_mode == 10, "fly changed the flight on its way out"


def test_a_vehicle_found_through_the_run_file_is_named(vehicle, tmp_path, monkeypatch, capsys):
    from morph_core import runfile

    s, cli = vehicle
    monkeypatch.setenv(runfile.RUN_DIR_ENV, str(tmp_path / "run"))
    url = f"udpout:127.0.0.1:{s.autopilot.listening_port()}"
    runfile.write_run_file([{"instance": 0, "sysid": 1, "client": url, "zenoh": []}], None)
    assert main(["--timeout", "5", "status"]) == 0
    err = capsys.readouterr().err
    assert re.search(rf"vehicle 1 of the morph-gcs sitl started \S+ by pid {os.getpid()} \(run file ", err), err
    assert main(["--timeout", "5", "--sysid", "2", "status"]) == 2
    assert "no running morph-gcs sitl has vehicle 2 (running: 1)" in capsys.readouterr().err
    Path(runfile.run_dir(), f"sitl-{os.getpid()}.json").unlink()


def test_waiting_for_a_vehicle_that_is_not_there_names_the_ones_heard():
    import socket

    from gcs_tools.client.gcs_client import GcsClient, GcsError

    with (
        GcsClient("udpin:127.0.0.1:0", target_system=2) as g,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other,
    ):
        mav = M.MAVLink(None, 8, 1)
        beat = mav.heartbeat_encode(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 12, 3, 3)

        def send():
            for _ in range(6):
                other.sendto(beat.pack(mav), ("127.0.0.1", g.local_port))
                time.sleep(0.2)

        sender = threading.Thread(target=send)
        sender.start()
        with pytest.raises(GcsError, match=r"no heartbeat from system 2 within 1\.5 s; heard vehicles: system 8"):
            g.wait_heartbeat(1.5)
        sender.join()
