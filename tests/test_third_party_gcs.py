"""Ground stations nobody here wrote (MAVProxy, MAVSDK-Python 4.x) drive the vehicle over loopback.

Each test starts a trimmed plant and an autopilot with two GCS links: the
fixture's own ``GcsClient`` (to check the effect on the vehicle from outside
the client under test) and a ``udpin:127.0.0.1:0`` link the third-party
client connects to with ``udpout``.  Before arming the plant does not step
(lockstep), so positions and altitudes are exact until the first arm; after
it the plant runs at tens of times real time, which is why a whole mission
fits in a second or two of wall time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import PATIENCE_S
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.params import INT32, SPECS
from gcs_tools.client.missionfile import save_mission
from morph_core.mission_item import MissionItem

pytestmark = pytest.mark.process

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")
EXTRA_LINK = ("--gcs", "udpin:127.0.0.1:0")
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
AUTO, RTL, LOITER = 10, 11, 12  # ArduPlane custom_mode numbers
NAV_WAYPOINT, LOITER_TIME, CHANGE_SPEED = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_DO_CHANGE_SPEED)


# ------------------------------------------------------------------ helpers


def drain(g, limit_s: float = 1.0) -> None:
    """Drop what the fixture's client has queued (PARAM_VALUEs of another client's transfers)."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and g.conn.recv_match(blocking=False) is not None:
        pass


def wait_param(g, name: str, value: float, timeout_s: float = PATIENCE_S) -> float:
    """The vehicle's value of ``name`` as our own client reads it, once it equals ``value``."""
    drain(g)
    deadline = time.monotonic() + timeout_s
    got = g.param_get(name).value
    while got != value and time.monotonic() < deadline:
        time.sleep(0.1)
        got = g.param_get(name).value
    return got


def wait_heartbeat(g, custom_mode: int, armed: bool, timeout_s: float = PATIENCE_S):
    return g.recv(
        "HEARTBEAT",
        timeout_s,
        cond=lambda m: m.custom_mode == custom_mode and bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED) == armed,
    )


def wait_reached(g, seqs, timeout_s: float = PATIENCE_S) -> set[int]:
    reached: set[int] = set()
    deadline = time.monotonic() + timeout_s
    while not set(seqs) <= reached and time.monotonic() < deadline:
        m = g.recv("MISSION_ITEM_REACHED", 0.5)
        if m is not None:
            reached.add(m.seq)
    return reached


def count_per_heartbeat(g, kind: str, heartbeats: int = 4) -> float:
    """How many ``kind`` messages come per HEARTBEAT interval (1 s on the vehicle's streams) on ``g``'s
    link, over ``heartbeats`` intervals: a rate relative to another stream of the same link, which a
    loaded machine slows alike, not a count in wall seconds."""
    g.recv("HEARTBEAT", PATIENCE_S)
    n = beats = 0
    deadline = time.monotonic() + PATIENCE_S
    while beats < heartbeats and time.monotonic() < deadline:
        m = g.recv(("HEARTBEAT", kind), 1.0)
        if m is not None and m.get_type() == "HEARTBEAT":
            beats += 1
        elif m is not None:
            n += 1
    return n / max(beats, 1)


def settled_hud(g, alt_m: float, airspeed_m_s: float, timeout_s: float = PATIENCE_S):
    """The first VFR_HUD within 5 m / 1 m/s of the targets (or the last one seen, at the deadline)."""
    deadline = time.monotonic() + timeout_s
    hud = None
    while time.monotonic() < deadline:
        hud = g.recv("VFR_HUD", 1.0) or hud
        if hud is not None and abs(hud.alt - alt_m) <= 5.0 and abs(hud.airspeed - airspeed_m_s) <= 1.0:
            break
    return hud


def start_sitl(sitl):
    s = sitl(*EXTRA_LINK, plant_args=TRIMMED)
    # Our client is not read while MAVProxy or MAVSDK are being waited for; its link keeps its own
    # rates (~45 datagrams/s), which would fill the default receive buffer in about 4 s.
    s.client.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    pos = s.client.recv("GLOBAL_POSITION_INT", PATIENCE_S)
    assert pos is not None
    return s, s.autopilot.listening_port(0), pos


def mission(pos, climb_m: float, speed_m_s: float, loiter_s: float, home_frame: int) -> list[MissionItem]:
    """Item 0 = home (ArduPilot), then a speed change, a climb and a loiter."""
    return [
        MissionItem(0, home_frame, NAV_WAYPOINT, current=1, x=pos.lat, y=pos.lon, z=pos.alt / 1000.0),
        MissionItem(1, M.MAV_FRAME_MISSION, CHANGE_SPEED, param1=0.0, param2=speed_m_s, param3=-1.0),
        MissionItem(2, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, NAV_WAYPOINT, z=climb_m),
        MissionItem(3, M.MAV_FRAME_MISSION, LOITER_TIME, param1=loiter_s),
    ]


# ------------------------------------------------------------------ MAVProxy


class MavProxy:
    """``mavproxy.py`` headless, commands on stdin; stdout collected as it comes (not line-clean)."""

    def __init__(self, port: int, workdir: Path):
        home = workdir / "mavproxy-home"
        home.mkdir()
        env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
        env["HOME"] = str(home)  # no ~/.mavinit.scr, no ~/.mavproxy
        self.proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}", "--no-state"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            cwd=home,
            env=env,
        )
        self._text = ""
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        fd = self.proc.stdout.fileno()
        while True:
            chunk = os.read(fd, 65536)
            if not chunk:
                return
            with self._cond:
                self._text += chunk.decode("utf-8", "replace")
                self._cond.notify_all()

    @property
    def output(self) -> str:
        with self._cond:
            return self._text

    def send(self, line: str) -> int:
        """Write one command; returns the output position before it (to expect its answers from)."""
        mark = len(self.output)
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()
        return mark

    def expect(self, pattern: str, since: int = 0, timeout_s: float = PATIENCE_S) -> re.Match:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                m = rx.search(self._text, since)
                if m is not None:
                    return m
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(
                        f"MAVProxy printed no {pattern!r} within {timeout_s:g} s; "
                        f"its output since:\n{self._text[since:][-3000:]}"
                    )
                self._cond.wait(min(remaining, 0.2))

    def close(self) -> None:
        """EOF on stdin makes MAVProxy unload its modules and exit; kill only as a fallback."""
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(5)
        self.proc.stdout.close()


@pytest.fixture
def mavproxy(tmp_path):
    """MAVProxy processes, each with a home of its own; all closed at the end."""
    if not MAVPROXY.exists():
        pytest.skip(f"MAVProxy is not installed ({MAVPROXY}): pip install -e '.[test]'")
    started: list[MavProxy] = []

    def start(port: int) -> MavProxy:
        workdir = tmp_path / f"mavproxy{len(started)}"
        workdir.mkdir()
        started.append(MavProxy(port, workdir))
        return started[-1]

    yield start
    for mp in started:
        mp.close()


@pytest.mark.slow
@pytest.mark.timeout(4 * PATIENCE_S)
def test_mavproxy_params_mission_mode_and_arm(sitl, mavproxy, tmp_path):
    s, port, pos = start_sitl(sitl)
    g = s.client
    mp = mavproxy(port)

    # Connect, and the full parameter download (after our FTP NAK: PARAM_REQUEST_LIST).
    mp.expect(r"Detected vehicle 1:1")
    mp.expect(r"(?<!AP: )Mode LOITER")
    mp.expect(rf"Received {len(SPECS)} parameters")

    # Parameters: show from the cache, set, read back through MAVProxy and through our own link.
    mark = mp.send("param show LQR_Q_V")
    mp.expect(r"LQR_Q_V\s+200\.0\b", mark)
    mark = mp.send("param show FS_GCS_ENABL")
    mp.expect(r"FS_GCS_ENABL\s+0\.0\b", mark)  # the GCS failsafe is off by default, as in ArduPlane
    mp.send("param set LQR_Q_V 250")  # silent on success
    mp.send("param set MIS_RESTART 1")  # INT32 on the vehicle; MAVProxy sends param_type REAL32
    assert wait_param(g, "LQR_Q_V", 250.0) == 250.0
    assert wait_param(g, "MIS_RESTART", 1.0) == 1.0
    mark = mp.send("param fetch LQR_Q_V")
    mp.expect(r"LQR_Q_V = 250\.0+\b", mark)
    mark = mp.send("param fetch MIS_RESTART")
    mp.expect(r"MIS_RESTART = 1\.0+\b", mark)
    mp.send("param set MIS_RESTART 0")
    assert wait_param(g, "MIS_RESTART", 0.0) == 0.0
    mark = mp.send("param show LQR_Q_V")
    mp.expect(r"LQR_Q_V\s+250\.0\b", mark)
    # Out of range: the vehicle echoes the unchanged value and MAVProxy tells the user.
    mark = mp.send("param set LQR_XI 1.5")
    mp.expect(r"Failed to set LQR_XI to 1\.5", mark)
    drain(g)
    assert g.param_get("LQR_XI").value == pytest.approx(0.2)
    assert "Failed to set LQR_Q_V" not in mp.output and "Failed to set MIS_RESTART" not in mp.output

    # Mission: a QGC WPL 110 file, item 0 = home, uploaded by `wp load` and downloaded by us.
    items = mission(pos, climb_m=60.0, speed_m_s=45.0, loiter_s=20.0, home_frame=M.MAV_FRAME_GLOBAL)
    path = save_mission(items, tmp_path / "climb.waypoints")
    mark = mp.send(f"wp load {path}")
    mp.expect(rf"Loaded 4 waypoints from {re.escape(str(path))}", mark)
    mp.expect(r"Sent all 4 waypoints", mark)
    mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", mark)
    got = g.mission_download(timeout_s=PATIENCE_S)
    # the file holds lat/lon in degrees: allow 1e-7 deg of rounding on the way back to degE7
    assert [
        (i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2, i.param3, i.param4, i.z) for i in got
    ] == [
        (i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2, i.param3, i.param4, i.z)
        for i in items
    ]
    assert all(abs(a.x - b.x) <= 1 and abs(a.y - b.y) <= 1 for a, b in zip(got, items))
    mark = mp.send("wp list")  # MAVProxy's own download: MISSION_REQUEST_INT for all seqs
    mp.expect(r"Requesting 4 waypoints", mark)
    mp.expect(r"\b178 2 \S+ \S+ \S+ p1=0\.0 p2=45\.0 p3=-1\.0 ", mark)
    mp.expect(r"\b16 3 \S+ \S+ 60\.000000 ", mark)
    mp.expect(r"\b19 2 \S+ \S+ \S+ p1=20\.0 ", mark)

    # Mode and arming as MAVProxy shows them, and as the vehicle reports them on the other link.
    mark = mp.send("mode AUTO")
    mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", mark)
    mp.expect(r"(?<!AP: )Mode AUTO", mark)
    assert wait_heartbeat(g, AUTO, armed=False) is not None
    mark = mp.send("arm throttle")
    mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", mark)
    mp.expect(r"\bARMED\b", mark)
    assert wait_heartbeat(g, AUTO, armed=True) is not None

    # The mission flies: speed change, climb to home + 60 m, loiter.
    assert wait_reached(g, [1, 2, 3]) == {1, 2, 3}
    hud = settled_hud(g, pos.alt / 1000.0 + 60.0, 45.0)
    assert hud is not None
    assert hud.alt == pytest.approx(pos.alt / 1000.0 + 60.0, abs=5.0)
    assert hud.airspeed == pytest.approx(45.0, abs=1.0)
    mp.expect(r"AP: Mission complete", mark)

    # A long text comes whole (two STATUSTEXT chunks), not cut at 50 characters.
    mark = mp.send("disarm")
    mp.expect(r"AP: Disarm refused in flight \(force with param2 = 21196\)", mark)

    # A completed mission flies again when AUTO is entered again, and after `wp clear` and a new load.
    mark = mp.send("mode LOITER")
    mp.expect(r"(?<!AP: )Mode LOITER", mark)
    mark = mp.send("mode AUTO")
    mp.expect(r"(?<!AP: )Mode AUTO", mark)
    assert wait_reached(g, [1, 2, 3]) == {1, 2, 3}
    mp.expect(r"AP: Mission complete", mark)
    mark = mp.send("mode LOITER")
    mp.expect(r"(?<!AP: )Mode LOITER", mark)
    mark = mp.send("wp clear")
    mp.expect(r"AP: Mission: 0 items stored", mark)
    mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", mark)
    mark = mp.send(f"wp load {path}")
    mp.expect(r"AP: Mission: 4 items stored", mark)  # this upload's, not the clear's ACK
    mark = mp.send("mode AUTO")
    mp.expect(r"(?<!AP: )Mode AUTO", mark)
    assert wait_reached(g, [1, 2, 3]) == {1, 2, 3}
    mp.expect(r"AP: Mission complete", mark)
    assert mp.proc.poll() is None, "MAVProxy exited early"


def attitude_time_ms(mp: MavProxy) -> int:
    """time_boot_ms of the last ATTITUDE MAVProxy has (its ``status ATTITUDE``)."""
    mark = mp.send("status ATTITUDE")
    return int(mp.expect(r"ATTITUDE \{time_boot_ms : (\d+)", mark).group(1))


def test_mavproxy_keeps_its_rates_and_sees_no_fence_and_a_running_clock(sitl, mavproxy):
    """Another ground station stops ATTITUDE on its own link: MAVProxy's ATTITUDE goes on. Before
    arming (a lockstep plant is held) time_boot_ms runs, and no geofence is announced."""
    s, port, pos = start_sitl(sitl)
    g = s.client
    mp = mavproxy(port)
    mp.expect(r"Detected vehicle 1:1")
    mp.expect(rf"Received {len(SPECS)} parameters")
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1) == M.MAV_RESULT_ACCEPTED
    g.recv("NO_SUCH_MESSAGE", 0.3)
    first_ms = attitude_time_ms(mp)
    time.sleep(1.5)
    later_ms = attitude_time_ms(mp)
    assert later_ms >= first_ms + 1000, "MAVProxy's ATTITUDE stopped, or time_boot_ms stood still"
    assert g.recv("ATTITUDE", 1.0) is None, "our link still gets ATTITUDE"
    g.recv("NO_SUCH_MESSAGE", 1.5)  # SYS_STATUS at 1 Hz (4 Hz as MAVProxy asked): seen several times
    assert "fence present" not in mp.output and "fence enabled" not in mp.output
    assert "fence breach" not in mp.output, "MAVProxy reads a clear geofence health bit as a breach"
    mark = mp.send("status SYS_STATUS")
    present = int(mp.expect(r"onboard_control_sensors_present : (\d+)", mark).group(1))
    assert not present & M.MAV_SYS_STATUS_GEOFENCE
    assert mp.proc.poll() is None, "MAVProxy exited early"


# ------------------------------------------------------------------ MAVSDK


async def first(gen, pred=lambda v: True, timeout_s: float = PATIENCE_S):
    """The first value of a MAVSDK subscription satisfying ``pred``; the last seen on timeout."""
    last = None

    async def scan():
        nonlocal last
        async with contextlib.aclosing(gen) as values:
            async for v in values:
                last = v
                if pred(v):
                    return v

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except TimeoutError:
        return last


def sdk_fields(it) -> tuple:
    return (
        it.seq,
        it.frame,
        it.command,
        it.current,
        it.autocontinue,
        it.param1,
        it.param2,
        it.param3,
        it.param4,
        it.x,
        it.y,
        it.z,
        it.mission_type,
    )


async def mavsdk_session(port: int, g, pos) -> None:
    from mavsdk import log_subscribe
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.mission_raw import MissionItem as SdkItem
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    sdk_log: list[str] = []
    log_subscribe(lambda level, msg, file, line: sdk_log.append(f"{level}: {msg}") or True)
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=PATIENCE_S)  # None on timeout
        assert system is not None, f"MAVSDK found no autopilot; its log: {sdk_log[-20:]}"
        plugins = tel, act, par, mr = (
            TelemetryAsync(system),
            ActionAsync(system),
            ParamAsync(system),
            MissionRawAsync(system),
        )
        try:
            assert await system.autopilot_type() == Autopilot.ARDUPILOT
            assert await system.vehicle_type() == Vehicle.FIXED_WING

            # Telemetry before arming (the plant does not step yet: exact values).
            assert await first(tel.subscribe_flight_mode()) == FlightMode.HOLD  # LOITER
            assert await first(tel.subscribe_armed()) is False
            # EXTENDED_SYS_STATE streamed: on the ground (held) until armed
            assert (
                await first(tel.subscribe_landed_state(), lambda s: s != LandedState.UNKNOWN) == LandedState.ON_GROUND
            )
            assert await first(tel.subscribe_in_air()) is False
            # no battery is modelled: BATTERY_STATUS says "not measured"; no RC receiver
            bat = await first(tel.subscribe_battery())
            assert bat is not None, "no BATTERY_STATUS"
            assert math.isnan(bat.current_battery_a) and math.isnan(bat.temperature_degc)
            assert bat.voltage_v == 0.0  # MAVSDK sums the cells it is given: none
            rc = await first(tel.subscribe_rc_status())
            assert rc is not None and not rc.is_available
            p = await first(tel.subscribe_position())
            assert p.latitude_deg == pytest.approx(pos.lat / 1e7, abs=1e-7)
            assert p.longitude_deg == pytest.approx(pos.lon / 1e7, abs=1e-7)
            assert p.absolute_altitude_m == pytest.approx(pos.alt / 1000.0, abs=0.01)

            # Parameters: int and float, C-cast int encoding, the whole list.
            assert await par.get_param_int("FS_GCS_ENABL") == 0  # off by default, as in ArduPlane
            assert await par.get_param_float("LQR_Q_V") == 200.0
            assert await par.get_param_float("LQR_XI") == pytest.approx(0.2)
            with pytest.raises(ParamError):
                await par.get_param_int("LQR_Q_V")  # a REAL32 param: WRONG_TYPE
            await par.set_param_int("MIS_RESTART", 1)
            await par.set_param_float("LQR_Q_V", 250.5)
            assert await par.get_param_int("MIS_RESTART") == 1
            assert await par.get_param_float("LQR_Q_V") == 250.5
            assert await asyncio.to_thread(wait_param, g, "MIS_RESTART", 1.0) == 1.0
            assert await asyncio.to_thread(wait_param, g, "LQR_Q_V", 250.5) == 250.5
            allp = await par.get_all_params()
            ints = {x.name: x.value for x in allp.int_params}
            floats = {x.name: x.value for x in allp.float_params}
            assert len(ints) + len(floats) == len(SPECS)
            assert set(ints) == {sp.name for sp in SPECS if sp.type == INT32}
            assert set(floats) == {sp.name for sp in SPECS if sp.type != INT32}
            assert ints["MIS_RESTART"] == 1 and ints["INITIAL_MODE"] == LOITER
            assert floats["LQR_Q_V"] == 250.5
            await par.set_param_int("MIS_RESTART", 0)

            # mission_raw: item 0 = home goes up and comes back as sent; our client sees the same.
            ours = mission(pos, climb_m=80.0, speed_m_s=45.0, loiter_s=30.0, home_frame=M.MAV_FRAME_GLOBAL_INT)
            items = [
                SdkItem(
                    seq=i.seq,
                    frame=i.frame,
                    command=i.command,
                    current=i.current,
                    autocontinue=i.autocontinue,
                    param1=i.param1,
                    param2=i.param2,
                    param3=i.param3,
                    param4=i.param4,
                    x=i.x,
                    y=i.y,
                    z=i.z,
                    mission_type=i.mission_type,
                )
                for i in ours
            ]
            await mr.upload_mission(items)
            down = await mr.download_mission()
            assert [sdk_fields(i) for i in down] == [sdk_fields(i) for i in items]
            assert await asyncio.to_thread(g.mission_download, PATIENCE_S) == ours

            # Actions: arm, start the mission, see it fly; hold; RTL; refused and forced disarm.
            await act.arm()
            assert await first(tel.subscribe_armed(), bool) is True
            assert await first(tel.subscribe_in_air(), bool) is True
            # MAVSDK's own rate requests stay on its link: ours keeps VFR_HUD at 4 Hz
            await tel.set_rate_fixedwing_metrics(1.0)
            # 4 Hz against the 1 Hz heartbeat; MAVSDK's 1 Hz, had it reached our link, would give about 1
            assert await asyncio.to_thread(count_per_heartbeat, g, "VFR_HUD") >= 2.5
            await mr.start_mission()  # DO_SET_MODE AUTO, then MISSION_START
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION) == FlightMode.MISSION
            progress = await first(mr.subscribe_mission_progress(), lambda m: m.total == 4 and m.current == 4)
            assert (progress.current, progress.total) == (4, 4), progress
            p = await first(tel.subscribe_position(), lambda p: abs(p.relative_altitude_m - 80.0) <= 5.0)
            assert p.relative_altitude_m == pytest.approx(80.0, abs=5.0)
            fw = await first(tel.subscribe_fixedwing_metrics(), lambda f: abs(f.airspeed_m_s - 45.0) <= 1.0)
            assert fw.airspeed_m_s == pytest.approx(45.0, abs=1.0)

            # the completed mission flies again when started again
            await act.hold()
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD) == FlightMode.HOLD
            await mr.start_mission()
            assert await asyncio.to_thread(wait_reached, g, [1, 2, 3], 60.0) == {1, 2, 3}

            # set_actuator on servo 5 moves the span (its documented -1..1: 0.5 is xi 0.75, servo5 1750 us)
            await act.set_actuator(5, 0.5)
            servo = await asyncio.to_thread(
                g.recv, "SERVO_OUTPUT_RAW", PATIENCE_S, lambda m: abs(m.servo5_raw - 1750) <= 2
            )
            assert servo is not None, "the span did not move to 0.75"
            with pytest.raises(ActionError):
                await act.set_actuator(2, 0.1)  # the elevator is the autopilot's

            # goto_location: GUIDED, then DO_REPOSITION; the altitude is flown, the track kept
            p = await first(tel.subscribe_position())
            goal = p.absolute_altitude_m + 30.0
            await act.goto_location(p.latitude_deg, p.longitude_deg, goal, 0.0)
            assert await asyncio.to_thread(wait_heartbeat, g, 15, True) is not None  # GUIDED (MAVSDK: UNKNOWN)
            p = await first(tel.subscribe_position(), lambda q: abs(q.absolute_altitude_m - goal) <= 3.0)
            assert p.absolute_altitude_m == pytest.approx(goal, abs=3.0)
            with pytest.raises(ActionError):
                await act.goto_location(p.latitude_deg, p.longitude_deg, 20000.0, 0.0)  # above ALT_MAX
            assert await asyncio.to_thread(wait_heartbeat, g, 15, True) is not None  # still GUIDED

            await act.hold()
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD) == FlightMode.HOLD
            await act.return_to_launch()
            assert (
                await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.RETURN_TO_LAUNCH)
                == FlightMode.RETURN_TO_LAUNCH
            )
            assert await asyncio.to_thread(wait_heartbeat, g, RTL, True) is not None

            refused = asyncio.ensure_future(first(tel.subscribe_status_text(), lambda t: "Disarm" in t.text))
            while not refused.done():  # the subscription may start after a refusal's text: refuse again
                with pytest.raises(ActionError):
                    await act.disarm()  # in flight: refused without the force code
                await asyncio.wait({refused}, timeout=1.0)
            text = await refused  # 52 characters: two STATUSTEXT chunks, put together by MAVSDK
            assert text is not None and text.text == "Disarm refused in flight (force with param2 = 21196)"
            assert await first(tel.subscribe_armed()) is True
            await act.kill()  # ARM_DISARM p1=0 p2=21196
            assert await first(tel.subscribe_armed(), lambda a: not a) is False
            assert await asyncio.to_thread(wait_heartbeat, g, RTL, False) is not None
        finally:
            for plugin in plugins:
                plugin.destroy()


@pytest.mark.slow
@pytest.mark.timeout(4 * PATIENCE_S)
def test_mavsdk_telemetry_params_mission_and_actions(sitl):
    pytest.importorskip("mavsdk.asyncio", reason="MAVSDK-Python 4.x is not installed: pip install -e '.[test]'")
    s, port, pos = start_sitl(sitl)
    asyncio.run(asyncio.wait_for(mavsdk_session(port, s.client, pos), 3 * PATIENCE_S))  # a hang, not a pace
