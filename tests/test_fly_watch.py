"""Flying a mission from the ground: the watch that ends a wait as soon as the flight cannot complete,
the targets and marks the plots draw, and ``morph-gcs fly`` against a live SITL."""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs_tools.cli import main
from gcs_tools.client.fly import MissionWatch, mission_targets
from gcs_tools.client.missionfile import save_mission
from gcs_tools.plots import plot_flight
from morph_core.gcs_wire import MODES
from morph_core.mission_item import MissionItem

REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ITEMS = [
    MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
    MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=44.0, param3=-1),
    MissionItem(2, REL, M.MAV_CMD_NAV_WAYPOINT, z=30.0),
    MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=5.0),
]


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def hb(mode="AUTO", armed=True):
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_FIXED_WING,
        M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        ARMED if armed else M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        MODES[mode],
        4,
        3,
    )


def att(t_s):
    return M.MAVLink_attitude_message(int(t_s * 1000), 0, 0.1, 0, 0, 0, 0)


def current(seq, state=M.MISSION_STATE_ACTIVE, total=4):
    return M.MAVLink_mission_current_message(seq, total, state, 0)


def text(s):
    return M.MAVLink_statustext_message(M.MAV_SEVERITY_WARNING, s.encode())


@pytest.fixture
def watch():
    clock = Clock()
    w = MissionWatch(ITEMS, [1, 2, 3], stall_s=10.0, item_timeout_s=60.0, clock=clock)
    w.clock_ = clock
    return w


def flying(w, t_s=1.0):
    w.feed(hb())
    w.feed(att(t_s))


def test_a_flight_that_goes_on_has_no_failure_and_says_where_it_is(watch):
    flying(watch)
    watch.feed(current(1))
    watch.feed(M.MAVLink_vfr_hud_message(40.2, 40.0, 90, 50, 5003.1, 0.5))
    for k in range(1, 12):
        watch.clock_.t += 1.0
        watch.feed(att(1.0 + 5 * k))
        assert watch.failure() is None
    assert watch.progress_line() == (
        "flying item 1 (DO_CHANGE_SPEED): flight time 56.0 s, V 40.2 m/s, h 5003.1 m; 0 of 3 items reached"
    )


@pytest.mark.parametrize(
    "events,reason",
    [
        ([hb("RTL"), text("GCS link lost: RTL")], "left AUTO for RTL"),
        ([text("Disarmed"), hb("AUTO", armed=False)], "disarmed (last message: 'Disarmed')"),
        (
            [
                current(1),
                text("mission target refused: airspeed 60 m/s outside AIRSPEED_MIN..AIRSPEED_MAX (30..50 m/s)"),
            ],
            "the vehicle refused a target of the mission: mission target refused: airspeed 60 m/s",
        ),
        ([text("Mission cleared: holding targets")], "mission was cleared during the flight (not by this fly"),
        (
            [current(0, M.MISSION_STATE_NO_MISSION, total=0)] * 2,
            "replaced during the flight: it holds 0 items, this flight uploaded 4",
        ),
    ],
)
def test_the_flight_ends_with_the_reason(watch, events, reason):
    flying(watch)
    for msg in events:
        watch.feed(msg)
    assert reason in watch.failure()


@pytest.mark.parametrize(
    "events,doubted,reason",
    [
        ([current(3)], [1, 2], "began the mission at item 3, not item 1: items [1, 2] will not be flown"),
        (
            [current(3, M.MISSION_STATE_COMPLETE)],
            [1, 2, 3],
            "complete, but items [1, 2, 3] were not reached (it did not restart the mission)",
        ),
        ([current(1), current(3)], [1, 2], "went on to item 3 without reaching items [1, 2]"),
    ],
)
def test_items_the_vehicle_is_past_are_a_question_and_its_no_ends_the_flight(watch, events, doubted, reason):
    """Past an item not heard reached is a skip or a lost MISSION_ITEM_REACHED: the vehicle is asked."""
    flying(watch)
    for msg in events:
        watch.feed(msg)
    assert watch.failure() is None and watch.doubted() == doubted
    watch.not_reached(doubted)
    assert reason in watch.failure() and watch.doubted() == []


def test_items_the_vehicle_says_it_reached_are_no_longer_in_doubt(watch):
    flying(watch)
    watch.feed(current(3, M.MISSION_STATE_COMPLETE))
    watch.reached(1, 0.5)
    watch.feed(M.MAVLink_mission_item_reached_message(2))
    assert watch.doubted() == [3]
    watch.reached(3, 9.0)
    watch.not_reached([])
    assert watch.doubted() == [] and watch.failure() is None
    watch.unanswered([2], "no COMMAND_ACK")
    assert "no MISSION_ITEM_REACHED was heard for items [2], and asking it" in watch.failure()


def test_one_late_mission_current_of_another_size_is_not_a_replaced_mission(watch):
    flying(watch)
    watch.feed(current(1, total=7))  # sent before the upload, delayed
    watch.feed(current(1))
    watch.feed(current(1, total=7))
    assert watch.failure() is None


def test_a_mission_that_starts_at_item_one_after_reports_is_not_a_skip(watch):
    flying(watch)
    watch.feed(M.MAVLink_mission_item_reached_message(1))  # its SYSTEM_TIME still on the way
    watch.feed(current(2))
    assert watch.failure() is None


def test_a_vehicle_that_never_flies_the_mission_is_named_after_the_stall_time(watch):
    for _ in range(9):
        watch.clock_.t += 1.0
        watch.feed(hb("LOITER", armed=False))
        assert watch.failure() is None
    watch.clock_.t += 1.5
    watch.feed(hb("LOITER", armed=False))
    assert "did not fly the mission" in watch.failure() and "mode LOITER, disarmed" in watch.failure()


def test_a_clock_that_stands_still_or_silence_ends_the_wait(watch):
    flying(watch, 20.0)
    watch.feed(text("Plant silent: holding trim outputs"))
    for _ in range(9):
        watch.clock_.t += 1.0
        watch.feed(att(20.0))  # telemetry goes on, simulated time does not
        assert watch.failure() is None
    watch.clock_.t += 1.0
    watch.feed(att(20.0))
    assert "clock has stood still for 10 s" in watch.failure() and "Plant silent" in watch.failure()
    quiet = MissionWatch(ITEMS, [1, 2, 3], stall_s=10.0, clock=watch.clock_)
    flying(quiet)
    watch.clock_.t += 10.0
    assert quiet.failure() == "nothing heard from the vehicle for 10 s"


def test_one_item_may_take_its_timeout_plus_its_hold_time(watch):
    flying(watch, 0.0)
    watch.reached(1, 0.0)
    watch.reached(2, 0.0)
    watch.feed(current(3))
    for t in (30.0, 64.9):  # loiter item: hold 5 s + timeout 60 s
        watch.clock_.t += 1.0
        watch.feed(att(t))
        assert watch.failure() is None
    watch.clock_.t += 1.0
    watch.feed(att(65.5))
    assert "item 3 (NAV_LOITER_TIME) not reached after 66 s" in watch.failure()


class FastVehicle:
    """A client double whose vehicle flies the whole mission, refusing item 1's airspeed on the way, while
    ``fly`` still waits for the home position after arming (lockstep outruns a ground station's start)."""

    def __init__(self, refusal_after_last: bool = False):
        self.last: dict = {}
        self.statustexts = ["Mission cleared: holding targets"]  # before the upload: not this flight's
        self.reached: list = []
        self.sends_sim_time = True
        self.armed_boot_s = None
        self.refusal_after_last = refusal_after_last
        self.t = 10.0

    def mission_upload(self, items):
        self.statustexts.append(f"Mission: {len(items)} items stored")

    def mission_set_current(self, seq):
        pass

    def set_mode(self, mode):
        self.statustexts.append("Mode AUTO")

    def boot_time_s(self):
        return self.t

    def arm(self):
        self.armed_boot_s = self.t
        self.statustexts.append("Armed in AUTO")
        return True

    def _fly_all(self):
        from gcs_tools.client.gcs_client import Reached

        refusal = "mission target refused: airspeed 44 m/s outside AIRSPEED_MIN..AIRSPEED_MAX (30..40 m/s)"
        for it in ITEMS[1:]:
            self.t += 5.0
            self.reached.append(Reached(it.seq, boot_s=self.t, sim_s=self.t - 10.0, settled=True))
            if it.seq == 1 and not self.refusal_after_last:
                self.statustexts.append(refusal)
        if self.refusal_after_last:
            self.statustexts.append(refusal)
        self.statustexts.append("Mission complete: holding last targets")

    def recv(self, types=None, timeout_s=None, cond=None):
        if types == "HOME_POSITION":
            self._fly_all()  # all of it, before the home position comes
            return M.MAVLink_home_position_message(0, 0, 4_990_000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
        return None

    def reached_again(self, seq):
        raise AssertionError("every item was heard with its clocks")


@pytest.mark.parametrize("after_last", [False, True], ids=["while-starting", "after-the-last-item"])
def test_a_target_the_vehicle_refused_fails_the_flight_whenever_it_came(after_last):
    """A refusal heard before the wait began (lockstep flew the mission while fly waited for the home
    position), or with the last item's announcement, was read past: fly reported every item reached and
    exited 0 on a vehicle that had skipped a target."""
    from gcs_tools.client.fly import fly_mission

    summary = fly_mission(FastVehicle(after_last), ITEMS, timeout_s=5.0, log=lambda line: None)
    assert summary.missing == [] and len(summary.reached) == 3
    assert summary.failure is not None and "refused a target of the mission" in summary.failure, summary.failure


def test_mission_targets_step_when_the_item_before_is_reached():
    reached = [{"seq": 1, "truth_time_s": 0.5}, {"seq": 2, "truth_time_s": 40.0}, {"seq": 3, "truth_time_s": 45.0}]
    targets = mission_targets(ITEMS, reached, home_alt_m=4990.0, end_s=60.0)
    assert targets["V_m_s"] == ([0.0, 60.0], [44.0, 44.0])
    assert targets["alt_m"] == ([0.5, 60.0], [5020.0, 5020.0])  # relative to home
    assert mission_targets(ITEMS, [], 4990.0)["alt_m"] == ([], [])  # item 2 never entered


def test_plots_take_targets_and_marks(tmp_path):
    cols = {
        k: [0.0, 1.0, 2.0]
        for k in (
            "time_s",
            "V_m_s",
            "alpha_rad",
            "theta_rad",
            "q_rad_s",
            "alt_m",
            "elevator_rad",
            "throttle_pct",
            "span",
        )
    }
    png = plot_flight(
        cols,
        tmp_path / "p.png",
        "t",
        marks=[(1.0, "item 1")],
        targets={"V_m_s": ([0.0, 2.0], [40.0, 40.0]), "span": 0.2},
    )
    assert png.read_bytes()[:4] == b"\x89PNG"


# --- against a live SITL ----------------------------------------------------------------------

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")


@pytest.fixture
def vehicle(sitl, tmp_path):
    s = sitl("--gcs", "udpin:127.0.0.1:0", plant_args=(*TRIMMED, "--log", str(tmp_path / "truth.csv")))
    return s, ["--connect", f"udpout:127.0.0.1:{s.autopilot.listening_port()}", "--timeout", "5"]


@pytest.mark.process
def test_a_mission_flies_twice_and_a_stopped_plant_ends_fly_at_once(vehicle, tmp_path, capsys):
    """The second fly, on a vehicle still armed from the first, counts its flight time from its own start,
    and its marks land on the truth log's clock, inside the truth log (not after its end)."""
    import json

    from gcs_tools.api import read_truth_rows
    from gcs_tools.client.tlog import marks_from_summary

    s, cli = vehicle
    path = tmp_path / "m.waypoints"
    save_mission(ITEMS, path)
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    assert main([*cli, "fly", str(path), "--json", str(first)]) == 0
    assert main([*cli, "mission", "clear"]) == 0
    capsys.readouterr()
    assert main([*cli, "fly", str(path), "--json", str(second)]) == 0, capsys.readouterr().err  # again: from item 1
    out = capsys.readouterr().out
    assert "items reached: 3; missing: none" in out and "flying in AUTO from item 1 (the vehicle was armed" in out
    a, b = (json.loads(f.read_text()) for f in (first, second))
    last_first = a["reached"][-1]
    assert b["reached"][-1]["flight_time_s"] <= last_first["flight_time_s"] + 15.0, "counted from an older arming"
    assert b["reached"][0]["truth_time_s"] > last_first["truth_time_s"], "truth time goes on from the first flight"
    truth_end = read_truth_rows(tmp_path / "truth.csv")["time_s"][-1]
    assert all(0.0 <= t <= truth_end for t, _ in marks_from_summary(second)), "a mark after the end of the data"
    assert re.search(r"item\s+3 NAV_LOITER_TIME\s+flight time\s+[\d.]+ s, truth time\s+[\d.]+ s", out), out
    longer = ITEMS[:3] + [MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=3000.0)]
    save_mission(longer, path)
    freeze = threading.Timer(3.0, lambda: os.kill(s.plant.proc.pid, signal.SIGSTOP))  # mid-flight
    freeze.start()
    t0 = time.monotonic()
    try:
        code = main([*cli, "fly", str(path), "--stall-timeout", "4", "--flight-timeout", "120"])
        waited = time.monotonic() - t0
    finally:
        freeze.join()
        os.kill(s.plant.proc.pid, signal.SIGCONT)
    err = capsys.readouterr().err
    assert code == 1 and "clock has stood still for 4 s" in err, err
    assert waited < 60, f"fly waited {waited:.0f} s"


def test_only_the_messages_right_behind_an_announcement_are_its_clocks():
    """MISSION_ITEM_REACHED, SIM_TIME_S, SYSTEM_TIME come back to back; a lossy or reordering link may drop
    or move them, and then the item has no clock (``fly`` asks the vehicle) rather than a wrong one."""
    from types import SimpleNamespace

    from gcs_tools.client.gcs_client import GcsClient

    g = SimpleNamespace(reached=[], sends_sim_time=False)

    def hear(*msgs):
        for m in msgs:
            GcsClient._clock_reached(g, m, m.get_type())

    def sim(boot_ms, t_s):
        return M.MAVLink_named_value_float_message(boot_ms, b"SIM_TIME_S", t_s)

    def st(boot_ms):
        return M.MAVLink_system_time_message(0, boot_ms)

    reached = M.MAVLink_mission_item_reached_message
    hear(reached(1), sim(2000, 1.5), st(2000), att(2.1))  # whole
    hear(reached(2), st(4000), att(4.1))  # its SIM_TIME_S lost
    hear(sim(6000, 5.5), reached(3), att(6.1), st(6200))  # its SIM_TIME_S moved ahead of it
    # an answer to a question (no SYSTEM_TIME behind it), then the next event, whose MISSION_ITEM_REACHED was
    # lost: that event's SIM_TIME_S is not the answer's
    hear(reached(1), sim(2000, 1.5), sim(9000, 8.5), st(9000))
    hear(reached(4))  # nothing yet behind it
    clocks = [(r.seq, r.boot_s, r.sim_s, r.settled, r.next_boot_s) for r in g.reached]
    assert clocks == [
        (1, 2.0, 1.5, True, 2.0),
        (2, 4.0, None, True, 4.0),
        (3, None, None, True, 6.2),
        (1, 2.0, 1.5, True, 9.0),
        (4, None, None, False, None),
    ]
    assert g.sends_sim_time
