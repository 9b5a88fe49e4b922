"""``morph-gcs`` subcommands, called as a user would, against a SITL on loopback."""

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import PATIENCE_S, alive
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.params import SPECS
from gcs_tools.cli import main
from gcs_tools.client.gcs_client import GcsClient
from gcs_tools.client.missionfile import load_mission, save_mission
from morph_core.mission_item import MissionItem

pytestmark = pytest.mark.process

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")


@pytest.fixture
def vehicle(sitl, tmp_path):
    """A SITL with a second, listening GCS link for the CLI; yields (sitl, cli args prefix)."""
    s = sitl("--gcs", "udpin:127.0.0.1:0", "--tlog", str(tmp_path / "flight.tlog"), plant_args=TRIMMED)
    return s, ["--connect", f"udpout:127.0.0.1:{s.autopilot.listening_port()}", "--timeout", "5"]


def mission_file(tmp_path, name="m.waypoints"):
    items = [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, x=473977420, y=85455940, z=5000.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=44.0, param3=-1),
        MissionItem(2, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, z=30.0),
        MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=5.0),
    ]
    path = tmp_path / name
    save_mission(items, path)
    return path, items


def test_params_list_get_set(vehicle, capsys):
    s, cli = vehicle
    assert main([*cli, "params", "list"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^LQR_Q_Q\s+30000$", out, re.M) and len(out.strip().splitlines()) == len(SPECS)
    assert main([*cli, "params", "set", "LQR_Q_H", "250"]) == 0
    assert main([*cli, "params", "get", "LQR_Q_H"]) == 0
    assert re.search(r"LQR_Q_H\s+250", capsys.readouterr().out)
    assert main([*cli, "params", "set", "LQR_XI", "3"]) == 1  # refused: the value stays
    assert "kept LQR_XI = 0.2" in capsys.readouterr().err


def test_mission_upload_download_clear(vehicle, tmp_path, capsys):
    s, cli = vehicle
    path, items = mission_file(tmp_path)
    assert main([*cli, "mission", "upload", str(path)]) == 0
    plan = tmp_path / "back.plan"
    assert main([*cli, "mission", "download", str(plan)]) == 0
    back = load_mission(plan)
    assert [(i.command, i.z, i.param2) for i in back] == [(i.command, i.z, i.param2) for i in items]
    assert main([*cli, "mission", "clear"]) == 0
    assert main([*cli, "mission", "download", str(tmp_path / "none.plan")]) == 2
    assert "no mission" in capsys.readouterr().err


def test_mode_arm_status_watch(vehicle, capsys):
    s, cli = vehicle
    assert main([*cli, "mode", "GUIDED"]) == 0
    assert main([*cli, "arm"]) == 0
    capsys.readouterr()
    assert main([*cli, "status", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["armed"] is True and doc["mode"] == "GUIDED"
    assert doc["airspeed_m_s"] == pytest.approx(40.0, abs=1.0) and doc["span"] == pytest.approx(0.2, abs=0.01)
    assert main([*cli, "watch", "--count", "2", "--rate", "5"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "GUIDED" in lines[-1] and "yes" in lines[-1]
    assert main([*cli, "mode", "FLYING"]) == 2
    assert main([*cli, "disarm"]) == 1  # in flight: refused (1), with what to do about it
    assert "disarm refused: the vehicle is flying; give --force" in capsys.readouterr().err


def test_fly_prints_a_summary_and_plot_reads_the_tlog(vehicle, tmp_path, capsys):
    s, cli = vehicle
    path, _ = mission_file(tmp_path)
    summary = tmp_path / "summary.json"
    assert main([*cli, "fly", str(path), "--json", str(summary)]) == 0
    out = capsys.readouterr().out
    assert "items reached: 3; missing: none" in out
    final = json.loads(summary.read_text())["final"]
    assert abs(final["alt_error_m"]) < 5.0 and abs(final["airspeed_error_m_s"]) < 1.0
    s.autopilot.stop()  # closes the tlog
    dump = subprocess.run(
        [
            str(Path(sys.executable).with_name("mavlogdump.py")),
            "--types",
            "MISSION_ITEM_REACHED",
            str(tmp_path / "flight.tlog"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dump.stdout.count("MISSION_ITEM_REACHED") >= 3  # pymavlink's own reader takes our tlog
    png = tmp_path / "flight.png"
    assert main(["plot", str(tmp_path / "flight.tlog"), "--out", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_no_vehicle_is_a_clear_error(capsys):
    assert main(["--connect", "udpin:127.0.0.1:0", "--timeout", "0.5", "status"]) == 2
    assert "no heartbeat" in capsys.readouterr().err


def _sitl_cli(*args):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gcs_tools.cli",
            "sitl",
            "--sim-port",
            "0",
            "--no-default-gcs",
            "--gcs",
            "udpin:127.0.0.1:0",
            "--zenoh-listen",
            "tcp/127.0.0.1:0",
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _listening_port(proc, lines=None):
    # readline blocks until the launcher says something; pytest's timeout ends a launcher that hangs
    while True:
        line = proc.stdout.readline()
        if not line:
            break
        if lines is not None:
            lines.append(line)
        m = re.search(r"listening on udpin:127\.0\.0\.1:(\d+)", line)
        if m:
            return int(m.group(1))
    raise AssertionError("sitl printed no GCS port")


def _children(proc):
    out = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


@pytest.mark.slow  # the learner's torch import: tens of seconds on a loaded machine
def test_sitl_starts_all_three_and_ctrl_c_stops_them():
    proc = _sitl_cli()
    try:
        said = []
        port = _listening_port(proc, said)
        assert any("QGroundControl and MAVProxy show the flight fast-forward" in ln for ln in said), said
        children = _children(proc)
        names = sorted(Path(f"/proc/{pid}/cmdline").read_text().split("\0")[2] for pid in children)
        assert names == ["autopilot.cli", "autopilot.learning.learner_node", "sitl_plant.cli"]
        with GcsClient(f"udpout:127.0.0.1:{port}") as g:
            g.wait_ready(PATIENCE_S)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(PATIENCE_S) == 0
    finally:
        proc.kill()
    # the launcher waits for each child before it exits: none may be left, at once, however slow the machine
    assert not any(alive(pid) for pid in children), "a SITL child outlived the launcher"


def test_sitl_says_which_child_died():
    proc = _sitl_cli()
    try:
        port = _listening_port(proc)
        autopilot = [pid for pid in _children(proc) if "autopilot.cli" in Path(f"/proc/{pid}/cmdline").read_text()]
        assert len(autopilot) == 1 and port
        subprocess.run(["kill", "-9", str(autopilot[0])])
        assert proc.wait(PATIENCE_S) == 1
        assert "morph-autopilot exited" in proc.stderr.read()
    finally:
        proc.kill()
