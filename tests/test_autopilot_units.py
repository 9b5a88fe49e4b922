"""Autopilot pieces without processes: parameters, missions, the controller interface, telemetry rates."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import Controller, FlightTarget
from autopilot.controllers.lqr import LqrFixedSpan, lqr_gain
from autopilot.gcs.telemetry import Schedule
from autopilot.mission import Home, MissionRunner, Targets
from autopilot.params import INT32, SPECS, ParamError, ParamStore, decode_value, encode_value
from autopilot.trim_cache import TrimCache
from morph_core.airframe import load_airframe
from morph_core.mission_item import MissionItem


@pytest.fixture(scope="module")
def trims():
    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


def test_every_controller_implements_the_interface(trims):
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.params import CONTROLLERS
    from autopilot.vehicle import build_controller

    model = LearnedModel.from_file(default_bundle_path())
    for i, name in enumerate(CONTROLLERS):
        store = ParamStore(None)
        store.set("CTRL_TYPE", i)
        c = build_controller(store, trims, model)
        assert isinstance(c, Controller) and c.name == name
        trim = c.set_target(FlightTarget(40.0, 5000.0))
        cmd = c.command(trim.state)
        assert (cmd.elevator_rad, cmd.throttle_pct) == pytest.approx(trim.inputs)  # zero error, trim input


def test_lqr_gain_solves_the_riccati_equation(trims):
    lin = trims.get(40.0, 5000.0, 0.2)
    Q, R = np.diag([200, 8000, 8000, 30000, 200.0]), np.diag([3000, 0.5])
    from scipy.linalg import solve_continuous_are

    P = solve_continuous_are(lin.A, lin.B, Q, R)
    residual = lin.A.T @ P + P @ lin.A - P @ lin.B @ np.linalg.solve(R, lin.B.T @ P) + Q
    assert np.max(np.abs(residual)) / np.max(np.abs(P)) < 1e-8
    K = lqr_gain(lin.A, lin.B, Q, R)
    assert np.all(np.linalg.eigvals(lin.A - lin.B @ K).real < 0)


def test_lqr_retrims_per_target_and_holds_its_span(trims):
    c = LqrFixedSpan(trims)
    a = c.set_target(FlightTarget(40.0, 5000.0))
    b = c.set_target(FlightTarget(45.0, 5050.0))
    assert a.xi == b.xi == 0.2 and b.throttle_pct != a.throttle_pct
    assert c.set_target(FlightTarget(40.0, 5000.0, xi=0.6)).xi == 0.6


def test_param_checks_and_int_encodings(tmp_path):
    store = ParamStore(tmp_path / "p.json")
    with pytest.raises(ParamError, match="outside"):
        store.set("LQR_XI", 1.2)
    with pytest.raises(ParamError, match="integer"):
        store.set("CTRL_TYPE", 0.5)
    with pytest.raises(ParamError, match="finite"):
        store.set("LQR_Q_V", math.nan)
    spec = store.by_name["FS_GCS_ENABL"]
    assert spec.type == INT32
    assert encode_value(spec, 1, bytewise=False) == 1.0
    wire = encode_value(spec, 1, bytewise=True)  # PX4 style: the int's bytes as a float
    assert wire != 1.0 and decode_value(spec, wire, INT32, bytewise=True) == 1.0
    assert all(len(s.name) <= 16 for s in SPECS)


def test_params_persist_and_a_bad_file_falls_back_to_defaults(tmp_path):
    path = tmp_path / "p.json"
    ParamStore(path).set("LQR_Q_V", 321.0)
    assert ParamStore(path).get("LQR_Q_V") == 321.0
    path.write_text("{not json")
    assert ParamStore(path).get("LQR_Q_V") == 200.0
    path.write_text(json.dumps({"LQR_XI": 7.0, "NOPE": 1}))  # out of range / unknown: ignored
    assert ParamStore(path).get("LQR_XI") == 0.2


def test_kill_9_during_writes_loses_nothing(tmp_path):
    """A child sets parameters in a tight loop; SIGKILL at random moments; the file is always whole."""
    path = tmp_path / "p.json"
    code = (
        "import sys; from autopilot.params import ParamStore\n"
        "s = ParamStore(sys.argv[1]); i = 0\n"
        "while True:\n"
        "    i += 1; s.set('LQR_Q_V', 100.0 + i % 1000)\n"
    )
    rng = np.random.default_rng(0)
    for _ in range(8):
        child = subprocess.Popen([sys.executable, "-c", code, str(path)])
        deadline = time.monotonic() + 120.0  # start-up is slow on a loaded machine: wait for writes
        while not path.exists() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert path.exists(), "the child never wrote its parameters"
        time.sleep(0.3 + 0.2 * rng.random())
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        stored = json.loads(path.read_text())  # never half-written
        # only values off their default are stored: a kill just after the loop set 200 leaves none
        assert 100.0 <= stored.get("LQR_Q_V", 200.0) < 1100.0
        assert ParamStore(path).get("LQR_Q_V") == stored["LQR_Q_V"]
    ParamStore(path)
    assert not [p for p in tmp_path.iterdir() if p.name != "p.json"], "temp files left behind after a reload"


HOME = Home(47.0, 8.0, 5000.0, 0.0)


def item(seq, command, frame=M.MAV_FRAME_MISSION, **kw):
    return MissionItem(seq, frame, command, **kw)


def test_mission_runner_targets_and_reached_order():
    items = [
        item(0, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT, z=5000.0),
        item(1, M.MAV_CMD_DO_CHANGE_SPEED, param2=45.0),
        item(2, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=50.0),
        item(3, M.MAV_CMD_NAV_LOITER_TIME, param1=10.0),
        item(4, 31999),
    ]  # unknown: skipped, never "reached"
    r = MissionRunner(items, HOME, Targets(40.0, 5000.0), alt_accept_m=5.0)
    assert r.update(0.0, 5000.0, 47.0, 8.0) == [1]
    assert (r.targets.airspeed_m_s, r.targets.alt_m) == (45.0, 5050.0)
    assert r.update(1.0, 5040.0, 47.0, 8.0) == []  # 10 m off: not yet
    assert r.update(2.0, 5046.0, 47.0, 8.0) == [2]
    assert r.update(11.0, 5050.0, 47.0, 8.0) == []  # loiter started at 2 s
    assert r.update(12.0, 5050.0, 47.0, 8.0) == [3]
    assert r.finished and r.skipped == [4]


def test_waypoint_waits_for_its_along_track_position_then_hold_time_times_out():
    north_1km = 47.0 + math.degrees(1000.0 / 6378137.0)
    items = [
        item(0, M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT, z=5000.0),
        item(
            1,
            M.MAV_CMD_NAV_WAYPOINT,
            M.MAV_FRAME_GLOBAL_INT,
            param1=20.0,
            x=round(north_1km * 1e7),
            y=80000000,
            z=5300.0,
        ),
    ]
    r = MissionRunner(items, HOME, Targets(40.0, 5000.0), alt_accept_m=5.0)
    assert r.update(0.0, 5000.0, 47.0, 8.0) == []
    assert r.update(10.0, 5000.0, 47.0 + math.degrees(900.0 / 6378137.0), 8.0) == []  # 900 m: not passed
    assert r.update(20.0, 5100.0, north_1km + 1e-6, 8.0) == []  # passed, 200 m low
    assert r.update(40.0, 5200.0, north_1km + 2e-6, 8.0) == [1]  # hold time ran out


def test_schedule_rates_and_disable():
    sch = Schedule()
    sch.set_interval(M.MAVLINK_MSG_ID_VFR_HUD, 0.1)
    sch.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, None)
    count = {M.MAVLINK_MSG_ID_VFR_HUD: 0, M.MAVLINK_MSG_ID_ATTITUDE: 0}
    for k in range(1000):  # 1 s in 1 ms ticks
        for m in sch.due(k / 1000.0):
            if m in count:
                count[m] += 1
    assert count[M.MAVLINK_MSG_ID_VFR_HUD] == 10 and count[M.MAVLINK_MSG_ID_ATTITUDE] == 0


def test_guided_speed_then_altitude_on_the_ground_keeps_both(trims):
    """Set before arming (as a script does for a scenario), the second change must not undo the first."""
    from autopilot.mission import MissionStore
    from autopilot.vehicle import GUIDED, Vehicle
    from morph_core.simlink import ActuatorCommand, SimState

    v = Vehicle(trims.airframe, ParamStore(None), MissionStore(None))
    v.on_step(
        SimState(
            0,
            35.0,
            0.1968,
            0.1729,
            0.0,
            4990.0,
            0.0,
            47.4,
            8.5,
            (35.0, 0.0, 0.0),
            (0.0, 0.0, -9.8),
            35.0,
            ActuatorCommand(0.0, 40.0, 0.2),
        ),
        time.monotonic(),
    )
    assert v.set_mode(GUIDED).ok
    assert v.change_speed(40.0).ok and v.change_altitude(5000.0).ok
    assert (v.guided.airspeed_m_s, v.guided.alt_m) == (40.0, 5000.0)


def test_a_model_the_controller_cannot_use_is_refused_and_the_old_one_kept(trims):
    from autopilot.learning.bundle import unpack_bundle
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.mission import MissionStore
    from autopilot.params import CONTROLLERS
    from autopilot.vehicle import Vehicle

    meta, arrays, digest = unpack_bundle(default_bundle_path().read_bytes())
    model = LearnedModel(meta, arrays, digest)
    params = ParamStore(None)
    params.set("CTRL_TYPE", CONTROLLERS.index("csdre_paper"))
    params.set("GAME_SPAN_EST", 1)  # the paper's classifier: a bundle without one is unusable
    v = Vehicle(trims.airframe, params, MissionStore(None), model=model)
    v.set_target(FlightTarget(40.0, 5000.0))
    sdc = v.controller.sdc
    no_classifier = LearnedModel(meta, {k: a for k, a in arrays.items() if not k.startswith("rho.")}, "x" * 64)
    assert v.set_model(no_classifier) is False
    assert v.model is model and v.controller.sdc is sdc
    assert any("model unusable by csdre_paper" in t for t in v.events.texts())
    assert v.set_model(LearnedModel(meta, arrays, "y" * 64)) is True and v.controller.sdc is not sdc


def test_timed_mission_item_runs_on_flight_time_across_a_plant_restart(trims):
    """A 15 s NAV_LOITER_TIME with a plant restart after 5 s ends after 15 s of flight, not 20."""
    from pymavlink.dialects.v20 import ardupilotmega as M
    from vehicle_doubles import trim_step

    from autopilot.events import Reached
    from autopilot.mission import MissionStore
    from autopilot.vehicle import AUTO, Vehicle
    from morph_core.simlink import PlantIdentity

    missions = MissionStore(None)
    missions.replace(
        [
            MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
            MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=15.0),
        ]
    )
    v = Vehicle(trims.airframe, ParamStore(None), missions)
    reached = []

    def step(run: int, t_s: float):
        return trim_step(round(t_s * 1e6), PlantIdentity(run, True))

    v.on_step(step(1, 0.0), time.monotonic())
    assert v.set_mode(AUTO).ok and v.arm().ok
    for k in range(1, 501):  # 5 s in the first plant run
        v.on_step(step(1, k * 0.01), time.monotonic())
    for k in range(0, 1200):  # a restarted plant: its time starts again at 0
        v.on_step(step(2, k * 0.01), time.monotonic())
        reached += [e.seq for e in v.events.drain() if isinstance(e, Reached)]
        if reached:
            break
    assert reached == [1]
    assert v.state.flight_time_s == pytest.approx(15.0, abs=0.02)
    assert v.state.time_s == pytest.approx(10.0, abs=0.02)
    assert v.estimator.restarts == 1


def test_a_refused_first_mission_target_holds_the_state_instead_of_failing_every_step(trims):
    """A mission whose first target is refused (limits changed after the upload) while no target
    was ever active: the vehicle says so once and holds, it does not fail on every step."""
    from pymavlink.dialects.v20 import ardupilotmega as M
    from vehicle_doubles import trim_step

    from autopilot.events import Text
    from autopilot.mission import MissionStore
    from autopilot.vehicle import AUTO, Vehicle
    from morph_core.simlink import PlantIdentity

    missions = MissionStore(None)
    missions.replace(
        [
            MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
            MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0.0, param2=500.0),
            MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=15.0),
        ]
    )
    v = Vehicle(trims.airframe, ParamStore(None), missions)

    def step(t_s: float):
        return trim_step(round(t_s * 1e6), PlantIdentity(1, True))

    v.on_step(step(0.0), time.monotonic())
    assert v.set_mode(AUTO).ok and v.arm(force=True).ok  # a forced arm sets no target before the mission
    assert v.nav.target is None
    texts = []
    for k in range(1, 301):
        v.on_step(step(k * 0.01), time.monotonic())
        texts += [e.text for e in v.events.drain() if isinstance(e, Text)]
    refused = [t for t in texts if t.startswith("mission target refused: airspeed 500 m/s")]
    assert len(refused) == 1, texts
    assert v.nav.target is not None and v.nav.target.airspeed_m_s == pytest.approx(40.0)
