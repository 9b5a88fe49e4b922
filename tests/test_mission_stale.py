"""A mission flown cannot be cleared by anybody but its ground station, nor by a stale frame of it.

The cause of "Mission cleared: holding targets" mid-flight (a QGC WPL mission flown with ``morph-gcs fly``
against ``morph-gcs sitl`` on a machine running other jobs): pymavlink binds a ``udpin`` port with SO_REUSEADDR, so a
second ``morph-gcs`` on the same port (any bare command: the default port, or the run file another job's
SITL left in the shared run directory) bound it beside ``fly``, took every datagram the vehicle sent there,
and spoke with ``fly``'s own address: the vehicle's udpout link, which hears only its ground station's
address, took its MISSION_CLEAR_ALL (or the COUNT 0 of an empty file) as ``fly``'s, and ``fly`` went on
showing "flying item 0". Now a client binds its port exclusively: the second one fails to open it.

The same undoing from one ground station alone, on a lossy link: a CLEAR_ALL re-sent while its ACK was on
the way, delayed past the upload that followed. The vehicle drops it now: it was numbered before frames
already acted on (:class:`autopilot.gcs.mission_service.FrameOrder`).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest
from conftest import PATIENCE_S
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.gcs.mission_service import FRESH_NUMBERS
from gcs_tools.bench.impair import DROP, HOLD, OVERTAKE, PARK, ImpairedLink, Impairment
from gcs_tools.bench.reliability import cpu_hogs, until_line
from gcs_tools.cli import main
from gcs_tools.client.fly import fly_mission
from gcs_tools.client.gcs_client import LOST_AFTER_S, GcsClient
from gcs_tools.client.missionfile import save_mission
from morph_core.mission_item import MissionItem

pytestmark = [pytest.mark.process, pytest.mark.slow]

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")


def flown_mission(loiter_s: float) -> list[MissionItem]:
    """Home, DO_CHANGE_SPEED 45, a waypoint 300 m north at +40 m, NAV_LOITER_TIME: the mission it happened to."""
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, current=1, x=473977420, y=85455940, z=5000.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=45.0, param3=-1),
        MissionItem(2, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, x=474004400, y=85455940, z=40.0),
        MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=loiter_s),
    ]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_second_ground_station_on_fly_s_port_cannot_clear_its_flight(sitl, tmp_path, capsys):
    port = free_port()
    s = sitl("--gcs", f"udpout:127.0.0.1:{port}", plant_args=TRIMMED)  # as sitl's default 14540 output
    path = save_mission(flown_mission(loiter_s=60.0), tmp_path / "m.waypoints")
    summary = tmp_path / "summary.json"
    fly = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gcs_tools.cli",
            "--connect",
            f"udpin:127.0.0.1:{port}",
            "fly",
            str(path),
            "--json",
            str(summary),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert until_line(fly, "armed in AUTO", PATIENCE_S)
        # a bare command of another job, on the same default port
        assert main(["--connect", f"udpin:127.0.0.1:{port}", "--timeout", "5", "mission", "clear"]) == 2
        err = capsys.readouterr().err
        assert "Address already in use" in err and "another ground station holds it" in err, err
        code = fly.wait(120.0)
        fly_err = fly.stderr.read()
    finally:
        fly.kill()
    assert code == 0, fly_err
    assert json.loads(summary.read_text())["missing"] == []
    assert not [t for t in s.client.statustexts if t.startswith("Mission cleared")]


def _msgid(data: bytes) -> int | None:
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5]
    return None


class LateClear:
    """A lossy radio at its worst: every MISSION_ACK back is lost until the ground station has re-sent its
    CLEAR_ALL; that copy is parked (the link holds it) until the flight that follows is under way.

    Every ACK, not the first: a link that duplicates may deliver the first CLEAR_ALL twice, and the vehicle
    answers both copies. The premise is the re-sent copy parked, not how the first went.

    Only this rule impairs the link. With 5 % random loss, duplication and reordering beside it, the flight's
    verdict depended on chance and on the machine's speed (which datagrams the random part hit): once the
    flight could not get item 1's announcement back whole in three requests, once the vehicle held 0 items
    after the release (a defect of the vehicle's, now reproduced on purpose: LateClearBeatsHeld). The client's
    lossy-link reporting has tests of its own (test_client_truthful.py)."""

    def __init__(self):
        self.clears = self.acks_lost = 0

    def __call__(self, data: bytes, toward_vehicle: bool):
        kind = _msgid(data)
        if toward_vehicle and kind == M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            self.clears += 1
            return PARK if self.clears == 2 else None
        if not toward_vehicle and kind == M.MAVLINK_MSG_ID_MISSION_ACK and self.clears < 2:
            self.acks_lost += 1
            return DROP
        return None


class LateClearBeatsHeld(LateClear):
    """LateClear, and a reordering link: the heartbeats sent after the parked copy are held back until the
    arming command has overtaken them, so they arrive after the upload and its MISSION_SET_CURRENT were acted
    on (the vehicle answered the mode change queued behind them). Early in a ground station's life they are
    numbered below FRESH_NUMBERS, so each arrives low and behind the vehicle's record, as a restart's first
    heartbeat does. The vehicle once took such a one for a restart and forgot the upload, and the released
    clear emptied the mission: the run with random impairment that showed it, reproduced."""

    def __init__(self):
        super().__init__()
        self.beats_held: list[int] = []
        self.overtaken = False

    def __call__(self, data: bytes, toward_vehicle: bool):
        verdict = super().__call__(data, toward_vehicle)
        if verdict is not None or not toward_vehicle or self.clears < 2 or self.overtaken:
            return verdict
        kind = _msgid(data)
        if kind == M.MAVLINK_MSG_ID_HEARTBEAT:
            self.beats_held.append(data[4])  # its frame number
            return HOLD
        if kind == M.MAVLINK_MSG_ID_COMMAND_LONG:
            msg = M.MAVLink(None).parse_char(data)
            if msg is not None and msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                self.overtaken = True
                return OVERTAKE
        return None


@pytest.mark.parametrize("rule_kind", [LateClear, LateClearBeatsHeld], ids=["late-clear", "and-beats-held"])
def test_a_clear_re_sent_and_delayed_on_a_lossy_loaded_link_cannot_undo_the_upload_that_followed(
    sitl, tmp_path, rule_kind
):
    stats = tmp_path / "autopilot.json"
    s = sitl("--gcs", "udpin:127.0.0.1:0", "--stats-json", str(stats), plant_args=TRIMMED)
    rule = rule_kind()
    hogs = cpu_hogs(1)  # loaded: the verdict must not depend on it
    try:
        with (
            ImpairedLink(
                s.autopilot.listening_port(),
                Impairment(),  # the rule alone (LateClear's docstring says why)
                rule=rule,
            ) as radio,
            GcsClient(f"udpout:127.0.0.1:{radio.port}", lost_after_s=LOST_AFTER_S) as g,
        ):
            g.wait_ready(10.0)
            # the ACKs lost, re-sent (parked), then acknowledged (an answer to a third copy, or to the first
            # when the vehicle answers it after the re-send)
            g.mission_clear(retries=8)
            assert rule.clears >= 2 and len(radio.parked) == 1
            released = []

            def log(line):
                if line.startswith("armed in AUTO"):
                    released.append(radio.release_parked())  # now, mid-flight, the stale copy arrives

            summary = fly_mission(g, flown_mission(loiter_s=20.0), timeout_s=120.0, log=log)
            stored = g.mission_download()
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert released == [1], "the late CLEAR_ALL was not delivered during the flight"
    if rule_kind is LateClearBeatsHeld:  # the premise: low heartbeats overtaken by the upload's last frame
        assert rule.overtaken and rule.beats_held and max(rule.beats_held) < FRESH_NUMBERS, rule.beats_held
    assert summary.failure is None and summary.missing == [], summary.failure
    assert len(stored) == 4, "the stale CLEAR_ALL cleared the mission"
    s.autopilot.stop()
    assert json.loads(stats.read_text())["missions"]["stale_frames_dropped"] >= 1


def test_the_link_delivers_what_it_held_right_after_the_datagram_that_overtook_it():
    """HOLD and OVERTAKE, the lossy radio's one-place reordering, on loopback sockets."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(2.0)

    def rule(data, toward):
        return {b"a": HOLD, b"b": HOLD, b"c": OVERTAKE}.get(data)

    with (
        ImpairedLink(sink.getsockname()[1], Impairment(), rule=rule) as radio,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ground,
    ):
        for data in (b"a", b"b", b"x", b"c", b"y"):
            ground.sendto(data, ("127.0.0.1", radio.port))
        got = [sink.recv(64) for _ in range(5)]
    sink.close()
    assert got == [b"x", b"c", b"a", b"b", b"y"]
    assert (radio.counts.passed, radio.counts.delayed, radio.counts.dropped) == (5, 2, 0)
