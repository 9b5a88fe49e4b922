"""Never acknowledge what did not happen, in process: an echo, a MISSION_ACK and a model verdict go out only
once the value is on disk; an upload with a target the vehicle would refuse is refused whole, with the
matching MISSION_ACK error; a stale mission frame (sent before one already acted on) cannot undo an upload.
The same against processes, with kill -9 right after each acknowledgement: ``test_durable_process.py``."""

from __future__ import annotations

import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M
from vehicle_doubles import RecordingLink, free_udp_port, small_mission, step

import morph_core.atomic as atomic
from autopilot.gcs.mission_service import FrameOrder
from autopilot.mission import MissionStore, TargetLimits, item_problem
from autopilot.params import ParamStore
from morph_core.atomic import BackgroundWriter
from morph_core.mission_item import MissionItem
from morph_core.simlink import PlantIdentity

RUN = PlantIdentity(3, True)
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@pytest.fixture(scope="module")
def trims():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.trim_cache import TrimCache
    from morph_core.airframe import load_airframe

    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


class HeldDisk:
    """Writes of the background writer wait until ``release()``: the window a kill -9 would fall into."""

    def __init__(self, monkeypatch, fail: str | None = None):
        self.gate = threading.Event()
        self.fail = fail
        real = atomic.write_atomic

        def held(path, data, mode=None):
            self.gate.wait(10.0)
            if self.fail:
                raise OSError(28, self.fail)
            real(path, data, mode)

        monkeypatch.setattr(atomic, "write_atomic", held)

    def release(self) -> None:
        self.gate.set()


def settle(writer: BackgroundWriter) -> None:
    assert writer.flush(5.0)


@pytest.fixture
def held_loop(tmp_path, trims, monkeypatch):
    """The vehicle loop with a background writer whose writes are held; yields (loop, link, disk, writer)."""
    from autopilot.loop import AutopilotLoop
    from autopilot.vehicle import Vehicle

    disk = HeldDisk(monkeypatch)
    writer = BackgroundWriter()
    vehicle = Vehicle(
        trims.airframe,
        ParamStore(tmp_path / "params.json", writer=writer),
        MissionStore(tmp_path / "mission.json", writer=writer),
    )
    link = RecordingLink("gcs")
    loop = AutopilotLoop(vehicle, [link], f"udpout:127.0.0.1:{free_udp_port()}")
    step(loop, 0, RUN)
    yield loop, link, disk, writer
    disk.release()
    writer.close()
    loop.close()


# ------------------------------------------------------------------ the writer's callbacks


def test_the_writer_calls_back_once_the_content_is_on_disk_and_only_when_delivered(tmp_path, monkeypatch):
    disk = HeldDisk(monkeypatch)
    w = BackgroundWriter()
    done = []
    try:
        w.when_written(tmp_path / "never.json", lambda e: done.append(("never", e)))
        assert w.deliver() == 1 and done == [("never", None)], "nothing pending: due at once"
        w.submit(tmp_path / "a.json", b"1")
        w.when_written(tmp_path / "a.json", lambda e: done.append(("a1", e)))
        w.submit(tmp_path / "a.json", b"2")  # coalesced with the first
        w.when_written(tmp_path / "a.json", lambda e: done.append(("a2", e)))
        time.sleep(0.2)
        assert w.deliver() == 0 and not (tmp_path / "a.json").exists(), "held: nothing is acknowledged"
        disk.release()
        settle(w)
        assert (tmp_path / "a.json").read_bytes() == b"2"
        assert done == [("never", None)], "written, but callbacks run only on the owner's deliver()"
        assert w.deliver() == 2 and done[1:] == [("a1", None), ("a2", None)]
    finally:
        disk.release()
        w.close()


def test_a_failed_write_is_reported_to_its_callback(tmp_path, monkeypatch):
    disk = HeldDisk(monkeypatch, fail="No space left on device")
    disk.release()
    w = BackgroundWriter()
    got = []
    try:
        w.submit(tmp_path / "p.json", b"x")
        w.when_written(tmp_path / "p.json", got.append)
        settle(w)
        w.deliver()
        assert len(got) == 1 and "No space left" in got[0]
    finally:
        w.close()


# ------------------------------------------------------------------ parameters


def test_a_parameter_echo_waits_for_the_disk_and_the_value_is_in_effect_meanwhile(held_loop):
    loop, link, disk, writer = held_loop
    link.feed(loop, M.MAVLink_param_set_message(1, 1, b"LQR_Q_H", 321.0, M.MAV_PARAM_TYPE_REAL32))
    assert loop.v.params.get("LQR_Q_H") == 321.0, "the value flies at once"
    loop._housekeeping(time.monotonic())
    assert not [m for m in link.of("PARAM_VALUE") if m.param_id == "LQR_Q_H"], "echoed before it was stored"
    disk.release()
    settle(writer)
    loop._housekeeping(time.monotonic())
    echo = [m for m in link.of("PARAM_VALUE") if m.param_id == "LQR_Q_H"]
    assert len(echo) == 1 and echo[0].param_value == 321.0
    assert '"LQR_Q_H": 321.0' in (loop.v.params.path.read_text())


def test_a_refused_set_is_answered_at_once_with_the_value_kept(held_loop):
    loop, link, _, _ = held_loop
    link.feed(loop, M.MAVLink_param_set_message(1, 1, b"LQR_XI", 3.0, M.MAV_PARAM_TYPE_REAL32))
    echo = [m for m in link.of("PARAM_VALUE") if m.param_id == "LQR_XI"]
    assert len(echo) == 1 and echo[0].param_value == pytest.approx(0.2)


def test_a_parameter_that_cannot_be_saved_is_said_so(tmp_path, trims, monkeypatch):
    from autopilot.loop import AutopilotLoop
    from autopilot.vehicle import Vehicle

    disk = HeldDisk(monkeypatch, fail="No space left on device")
    disk.release()
    writer = BackgroundWriter()
    vehicle = Vehicle(trims.airframe, ParamStore(tmp_path / "p.json", writer=writer), MissionStore(None))
    link = RecordingLink("gcs")
    loop = AutopilotLoop(vehicle, [link], f"udpout:127.0.0.1:{free_udp_port()}")
    try:
        link.feed(loop, M.MAVLink_param_set_message(1, 1, b"LQR_Q_H", 300.0, M.MAV_PARAM_TYPE_REAL32))
        settle(writer)
        loop._housekeeping(time.monotonic())
        assert any("LQR_Q_H in effect but not saved" in t and "No space" in t for t in link.texts())
        assert [m.param_value for m in link.of("PARAM_VALUE") if m.param_id == "LQR_Q_H"] == [300.0]
    finally:
        writer.close()
        loop.close()


# ------------------------------------------------------------------ missions


def upload(link, loop, items, *, seq0: int = 0):
    """A ground station's upload of ``items`` (frames numbered from ``seq0``): COUNT, then each item asked for."""
    gcs = M.MAVLink(None, 255, 190)
    gcs.seq = seq0

    def send(msg):
        for parsed in link.parse(msg.pack(gcs)):
            loop._handle_gcs(link, parsed)
        gcs.seq = (gcs.seq + 1) % 256

    send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    for it in items:
        req = link.of("MISSION_REQUEST_INT")
        if not req or req[-1].seq != it.seq:
            break
        link.sent.remove(req[-1])
        send(
            M.MAVLink_mission_item_int_message(
                1,
                1,
                it.seq,
                it.frame,
                it.command,
                0,
                1,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x,
                it.y,
                it.z,
                0,
            )
        )
    return gcs


def test_a_mission_ack_waits_for_the_disk_and_the_new_mission_is_flown_only_then(held_loop):
    loop, link, disk, writer = held_loop
    upload(link, loop, small_mission())
    loop._housekeeping(time.monotonic())
    assert not link.of("MISSION_ACK") and loop.v.missions.items == [], "acknowledged (or flown) before stored"
    disk.release()
    settle(writer)
    loop._housekeeping(time.monotonic())
    assert [a.type for a in link.of("MISSION_ACK")] == [M.MAV_MISSION_ACCEPTED]
    assert len(loop.v.missions.items) == 3 and (loop.v.missions.path.read_text().count('"seq"') == 3)


def test_a_mission_that_cannot_be_saved_is_refused_and_the_old_one_kept(tmp_path, trims, monkeypatch):
    from autopilot.loop import AutopilotLoop
    from autopilot.vehicle import Vehicle

    writer = BackgroundWriter()
    missions = MissionStore(tmp_path / "m.json", writer=writer)
    vehicle = Vehicle(trims.airframe, ParamStore(None), missions)
    link = RecordingLink("gcs")
    loop = AutopilotLoop(vehicle, [link], f"udpout:127.0.0.1:{free_udp_port()}")
    step(loop, 0, RUN)
    try:
        upload(link, loop, small_mission())
        settle(writer)
        loop._housekeeping(time.monotonic())
        assert link.of("MISSION_ACK")[-1].type == M.MAV_MISSION_ACCEPTED
        disk = HeldDisk(monkeypatch, fail="Read-only file system")
        disk.release()
        link.sent.clear()
        upload(link, loop, small_mission()[:2], seq0=10)
        settle(writer)
        loop._housekeeping(time.monotonic())
        assert link.of("MISSION_ACK")[-1].type == M.MAV_MISSION_ERROR
        assert any("Mission not saved" in t and "mission unchanged" in t for t in link.texts())
        assert len(loop.v.missions.items) == 3
    finally:
        writer.close()
        loop.close()


LIMITS = TargetLimits(30.0, 70.0, 100.0, 9000.0)


@pytest.mark.parametrize(
    "item,result,why",
    [
        (
            MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=500.0),
            M.MAV_MISSION_INVALID_PARAM2,
            "airspeed 500 m/s outside AIRSPEED_MIN..AIRSPEED_MAX (30..70 m/s)",
        ),
        (
            MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=20.0),
            M.MAV_MISSION_INVALID_PARAM2,
            "airspeed 20 m/s",
        ),
        (
            MissionItem(1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=9500.0),
            M.MAV_MISSION_INVALID_PARAM7,
            "altitude 9500 m outside ALT_MIN..ALT_MAX (100..9000 m)",
        ),
        (
            MissionItem(1, REL, M.MAV_CMD_NAV_WAYPOINT, z=4500.0),
            M.MAV_MISSION_INVALID_PARAM7,
            "altitude 9500 m outside ALT_MIN..ALT_MAX (100..9000 m) (4500 m above home)",
        ),
    ],
)
def test_a_target_the_vehicle_would_refuse_is_an_invalid_item(item, result, why):
    got = item_problem(item, LIMITS, home_alt_m=5000.0)
    assert got is not None and got[0] == result and why in got[1]


@pytest.mark.parametrize(
    "item",
    [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=0.0),  # home is no target
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=-1.0),  # keep the speed
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=float("nan")),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=45.0),
        MissionItem(1, REL, M.MAV_CMD_NAV_WAYPOINT, z=40.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=30.0),
    ],
)
def test_a_target_within_the_limits_is_fine(item):
    assert item_problem(item, LIMITS, home_alt_m=5000.0) is None


def test_a_relative_altitude_without_a_home_is_left_to_the_flight():
    assert item_problem(MissionItem(1, REL, M.MAV_CMD_NAV_WAYPOINT, z=1e6), LIMITS, home_alt_m=None) is None


def test_an_upload_with_a_refused_target_ends_with_its_error_and_reason_and_changes_nothing(held_loop):
    loop, link, disk, writer = held_loop
    disk.release()
    items = small_mission()[:1] + [
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param2=500.0),
        MissionItem(2, REL, M.MAV_CMD_NAV_WAYPOINT, z=40.0),
    ]
    upload(link, loop, items)
    ack = link.of("MISSION_ACK")
    assert [a.type for a in ack] == [M.MAV_MISSION_INVALID_PARAM2]
    text = link.texts()[-1]
    assert text.startswith("Mission item 1 refused: airspeed 500 m/s outside AIRSPEED_MIN..AIRSPEED_MAX")
    assert link.sent.index(ack[0]) > max(i for i, m in enumerate(link.sent) if m.get_type() == "STATUSTEXT"), (
        "the reason comes before the ACK, so a ground station has it when the refusal arrives"
    )
    settle(writer)
    assert loop.v.missions.items == [] and not link.of("MISSION_REQUEST_INT")[2:], "no item asked after it"


# ------------------------------------------------------------------ stale frames


def frame(msg, seq: int, sysid: int = 255):
    mav = M.MAVLink(None, sysid, 190)
    mav.seq = seq
    return M.MAVLink(None).parse_char(msg.pack(mav))


HEARTBEAT = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)


def test_frame_order_tells_a_frame_sent_before_the_newest_acted_on():
    clock = [0.0]
    order = FrameOrder(lambda: clock[0], window_s=10.0)
    clear = M.MAVLink_mission_clear_all_message(1, 1, 0)
    order.acted("link", frame(M.MAVLink_mission_count_message(1, 1, 4, 0), 9))
    assert not order.stale("link", frame(clear, 7)), "a sender without heartbeats (a script) is never judged"
    order.heartbeat("link", frame(HEARTBEAT, 8))
    order.acted("link", frame(M.MAVLink_mission_count_message(1, 1, 4, 0), 9))
    assert order.stale("link", frame(clear, 7)), "sent before the COUNT that was acted on"
    assert not order.stale("link", frame(clear, 10)) and not order.stale("link", frame(clear, 9))
    assert not order.stale("other link", frame(clear, 7)) and not order.stale("link", frame(clear, 7, sysid=254))
    order.acted("link", frame(clear, 250))
    assert order.stale("link", frame(clear, 200)) and not order.stale("link", frame(clear, 3)), "8-bit wrap"
    order.acted("link", frame(clear, 100))
    order.heartbeat("link", frame(HEARTBEAT, 0))  # it started again: numbers from 0
    assert not order.stale("link", frame(clear, 2))
    order.acted("link", frame(clear, 100))
    clock[0] = 2.5
    order.heartbeat("link", frame(HEARTBEAT, 99))  # one the link delayed: the record stays
    assert order.stale("link", frame(clear, 98))
    order.heartbeat("link", frame(HEARTBEAT, 120))  # a heartbeat after the op changes nothing
    clock[0] = 10.5
    assert not order.stale("link", frame(clear, 50)), "a record is forgotten after the window"


def test_a_heartbeat_the_link_held_back_early_in_a_sender_s_life_does_not_forget_the_record():
    """A ground station's first frames are all numbered below FRESH_NUMBERS, so a heartbeat a reordering link
    held back behind the mission frame after it is low and behind the record, as a restart's first is. Taken
    for a restart, it forgot the upload, and the CLEAR_ALL the link delayed (frame 4) then cleared the mission
    mid-flight. The heartbeat before it tells them apart."""
    clock = [0.0]
    order = FrameOrder(lambda: clock[0], window_s=10.0)
    clear = M.MAVLink_mission_clear_all_message(1, 1, 0)
    set_current = M.MAVLink_mission_set_current_message(1, 1, 0)
    order.heartbeat("link", frame(HEARTBEAT, 2))
    clock[0] = 1.0
    order.heartbeat("link", frame(HEARTBEAT, 9))
    order.acted("link", frame(set_current, 15))  # sent after heartbeat 12, which the link held back
    order.heartbeat("link", frame(HEARTBEAT, 12))
    assert order.stale("link", frame(clear, 4)), "the delayed heartbeat forgot the upload"
    order.heartbeat("link", frame(HEARTBEAT, 12))  # a copy of it, later still
    assert order.stale("link", frame(clear, 4))
    order.heartbeat("link", frame(HEARTBEAT, 9))  # a copy of the one before, later still: taken for a restart
    assert order.stale("link", frame(clear, 4)), "a frame numbered before the supposed restart is still stale"
    assert not order.stale("link", frame(clear, 10)), "at or after it, the restarted sender's"
    clock[0] = 2.0
    order.heartbeat("link", frame(HEARTBEAT, 0))  # the ground station started again
    assert not order.stale("link", frame(clear, 4)), "a restart's frames are numbered afresh, not stale"
    assert not order.stale("link", frame(clear, 1)) and not order.stale("link", frame(clear, 14))
    order.acted("link", frame(clear, 4))
    order.heartbeat("link", frame(HEARTBEAT, 1))  # its next heartbeat
    assert order.stale("link", frame(clear, 3)), "the restarted sender's own record is followed"


def test_a_stale_clear_cannot_undo_the_upload_that_followed_it(tmp_path, trims):
    """The cause a lossy link gives: MISSION_CLEAR_ALL re-sent while its ACK was on the way (frame 1), delayed
    past the upload that followed (frames 2..); arriving now, it was sent before frames already acted on."""
    from autopilot.loop import AutopilotLoop
    from autopilot.vehicle import Vehicle

    vehicle = Vehicle(trims.airframe, ParamStore(None), MissionStore(None))
    link = RecordingLink("gcs")
    loop = AutopilotLoop(vehicle, [link], f"udpout:127.0.0.1:{free_udp_port()}")
    step(loop, 0, RUN)
    try:
        for parsed in link.parse(frame_bytes(HEARTBEAT, 0)):  # a ground station: it announces itself
            loop.missions.heartbeat(link, parsed)  # (what the loop does with each heartbeat)
        for parsed in link.parse(frame_bytes(M.MAVLink_mission_clear_all_message(1, 1, 0), 0)):
            loop._handle_gcs(link, parsed)
        upload(link, loop, small_mission(), seq0=2)
        assert len(vehicle.missions.items) == 3
        for seq in (1, 0):  # the re-sent copy, then the original delayed
            for parsed in link.parse(frame_bytes(M.MAVLink_mission_clear_all_message(1, 1, 0), seq)):
                loop._handle_gcs(link, parsed)
        assert len(vehicle.missions.items) == 3, "a stale CLEAR_ALL undid the upload"
        assert loop.missions.stale == 2 and any("stale MISSION_CLEAR_ALL dropped" in t for t in link.texts())
        assert sum("stale" in t for t in link.texts()) == 1, "reported once, counted always"
        for parsed in link.parse(frame_bytes(M.MAVLink_mission_clear_all_message(1, 1, 0), 8)):
            loop._handle_gcs(link, parsed)  # a new clear, numbered after the upload
        assert vehicle.missions.items == []
    finally:
        loop.close()


def frame_bytes(msg, seq: int) -> bytes:
    mav = M.MAVLink(None, 255, 190)
    mav.seq = seq
    return msg.pack(mav)
