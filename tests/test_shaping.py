"""The reference shaper: demands that reach their target exactly within their rate, acceleration and energy
limits, the feed-forward, the integrators, REF_MODE, hostile inputs, and flights whose equilibrium is the target."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME
from autopilot import data_path as autopilot_data
from autopilot.controllers import FlightTarget
from autopilot.params import ParamStore
from autopilot.pipeline import ErrorClip, NoShaping
from autopilot.shaping import INT_MAX_H_M, ReferenceSample, ReferenceSelect, TecsShaper, _share_energy, reference_sample
from morph_core.airframe import load_airframe
from morph_core.simlink import ActuatorCommand
from morph_core.trim import trim_level

AF = load_airframe(autopilot_data(DEFAULT_AIRFRAME))
DT = 0.01


def _params(**values) -> ParamStore:
    p = ParamStore(None)
    for k, v in values.items():
        p.set(k, v)
    return p


def _run(shaper: TecsShaper, x0, target: FlightTarget, seconds: float, follow: bool = True):
    """Demands over ``seconds``, the 'aircraft' following them exactly (state = the reference)."""
    trim = trim_level(AF, target.airspeed_m_s, target.alt_m, 0.2 if target.xi is None else target.xi)
    x = list(x0)
    out = []
    for k in range(int(round(seconds / DT)) + 1):
        seen = shaper.shape(x, target, trim, k * DT)
        s = shaper.sample
        out.append((k * DT, s, seen))
        if follow:
            x = list(s.x_ref)
    return trim, out


@pytest.mark.parametrize(
    "v0, h0, v_t, h_t",
    [
        (40.0, 4900.0, 40.0, 5100.0),
        (40.0, 5000.0, 40.0, 4999.0),
        (30.0, 5000.0, 50.0, 5000.0),
        (50.0, 5000.0, 30.0, 5000.0),
        (35.0, 4900.0, 50.0, 5150.0),
        (40.0, 5000.0, 40.3, 5000.2),
    ],
)
def test_demands_reach_the_target_exactly_within_their_limits(v0, h0, v_t, h_t):
    p = _params(TECS_INT_TAU=0.0)
    shaper = TecsShaper(p.get, AF)
    trim0 = trim_level(AF, v0, h0, 0.2)
    target = FlightTarget(v_t, h_t)
    trim, out = _run(shaper, trim0.state, target, 400.0)
    climb, sink, acc = p.get("TECS_CLMB_MAX"), p.get("TECS_SINK_MAX"), p.get("TECS_ACC_MAX")
    vacc, jerk = p.get("TECS_VERT_ACC"), p.get("TECS_JERK_MAX")
    rates = np.array([(s.climb_rate_m_s, s.airspeed_rate_m_s2) for _, s, _ in out])
    assert rates[:, 0].max() <= climb + 1e-9 and -rates[:, 0].min() <= sink + 1e-9
    assert np.abs(rates[:, 1]).max() <= acc + 1e-9
    assert np.abs(np.diff(rates[:, 0])).max() <= vacc * DT + 1e-9
    assert np.abs(np.diff(rates[:, 1])).max() <= jerk * DT + 1e-9
    for _, s, _ in out:  # the energy rate never beyond what the throttle can give
        if math.isfinite(s.energy_rate_max_w_kg):
            assert s.energy_rate_w_kg <= s.energy_rate_max_w_kg * (1 + 1e-9) + jerk * v_t * DT
    _, last, seen = out[-1]
    assert last.arrived and last.x_ref[0] == trim.airspeed_m_s and last.x_ref[4] == trim.alt_m
    # on the target, the controller sees the state as it is: the equilibrium is the target's
    assert seen == pytest.approx(tuple(trim.state), abs=1e-12)
    # and the demands never go past the target (a braking onto it, not an overshoot)
    vs, hs = np.array([s.x_ref[0] for _, s, _ in out]), np.array([s.x_ref[4] for _, s, _ in out])
    assert ((vs - v_t) * np.sign(v_t - v0 or 1)).max() <= 1e-4 and ((hs - h_t) * np.sign(h_t - h0 or 1)).max() <= 1e-4


def test_the_energy_goes_where_the_speed_weight_says():
    """A climb and a speed-up at once, short of energy: speed first (2), height first (0), shared (1)."""
    first = {}
    for w in (0.0, 1.0, 2.0):
        shaper = TecsShaper(_params(TECS_SPDWEIGHT=w).get, AF)
        _, out = _run(shaper, trim_level(AF, 35.0, 4900.0, 0.2).state, FlightTarget(50.0, 5150.0), 60.0)
        s = out[1500][1]  # 15 s in: both demands moving, energy short
        assert s.energy_rate_w_kg == pytest.approx(s.energy_rate_max_w_kg, rel=1e-3)
        first[w] = (s.airspeed_rate_m_s2 * s.x_ref[0], 9.8 * s.climb_rate_m_s)
    assert first[2.0][0] > first[1.0][0] > first[0.0][0]  # the speed's share of the energy rate
    assert first[0.0][1] > first[1.0][1] > first[2.0][1]  # the height's


def test_share_energy_keeps_each_share_and_passes_on_what_is_unused():
    assert _share_energy(10.0, 10.0, 30.0, -30.0, 0.5) == (10.0, 10.0)  # enough for both
    assert _share_energy(40.0, 40.0, 30.0, -30.0, 0.5) == (15.0, 15.0)
    assert _share_energy(5.0, 40.0, 30.0, -30.0, 0.5) == (5.0, 25.0)  # speed's unused share to height
    assert _share_energy(40.0, 40.0, 30.0, -30.0, 1.0) == (30.0, 0.0)
    assert _share_energy(-40.0, -40.0, 30.0, -30.0, 0.0) == (0.0, -30.0)  # short of braking: height first


def test_the_feed_forward_is_the_demanded_points_trim_and_the_thrust_of_its_energy_rate():
    shaper = TecsShaper(_params().get, AF)
    target = FlightTarget(40.0, 5100.0)
    trim, out = _run(shaper, trim_level(AF, 40.0, 4900.0, 0.2).state, target, 30.0)
    s = out[2000][1]  # climbing steadily at 20 s
    assert s.airspeed_rate_m_s2 == 0.0 and s.climb_rate_m_s > 1.0
    level = trim_level(AF, 40.0, s.x_ref[4], 0.2)
    gamma = math.asin(s.climb_rate_m_s / 40.0)
    thrust = AF.mass_kg * AF.gravity_m_s2 * math.sin(gamma) / (AF.thrust_per_pct_N * math.cos(s.x_ref[1]))
    assert s.u_ref[1] == pytest.approx(level.throttle_pct + thrust, abs=0.05)
    assert s.x_ref[1] == pytest.approx(level.alpha_rad, abs=1e-4)
    assert s.x_ref[2] == pytest.approx(level.alpha_rad + gamma, abs=1e-4)
    cmd = shaper.feed_forward(ActuatorCommand(trim.elevator_rad, trim.throttle_pct, 0.2), out[-1][0])
    assert cmd.throttle_pct == pytest.approx(out[-1][1].u_ref[1])


def test_integrators_remove_a_steady_offset_and_hold_while_saturated():
    shaper = TecsShaper(_params(TECS_INT_TAU=5.0).get, AF)  # errors within the band: integrated
    target = FlightTarget(40.0, 5000.0)
    trim = trim_level(AF, 40.0, 5000.0, 0.2)
    shaper.shape(trim.state, target, trim, -DT)  # the demands start on the target
    x = list(trim.state)
    x[4] -= 2.0  # then 2 m low, for ever: the integrator grows towards it
    for k in range(200):
        shaper.shape(x, target, trim, k * DT)
        shaper.feed_forward(ActuatorCommand(trim.elevator_rad, trim.throttle_pct, 0.2), k * DT)
    i_h = shaper.sample.integrator[1]
    assert i_h == pytest.approx(2.0 * 200 * DT / 5.0, rel=1e-9)
    for k in range(200, 400):  # throttle saturated: the integrators hold
        shaper.shape(x, target, trim, k * DT)
        shaper.feed_forward(ActuatorCommand(trim.elevator_rad, 150.0, 0.2), k * DT)
    assert shaper.sample.integrator[1] == pytest.approx(i_h + 2.0 * DT / 5.0, rel=1e-9)  # one step before it knew
    for k in range(400, 100000):
        shaper.shape(x, target, trim, k * DT)
        shaper.feed_forward(ActuatorCommand(trim.elevator_rad, trim.throttle_pct, 0.2), k * DT)
    assert shaper.sample.integrator[1] == INT_MAX_H_M  # bounded


def test_hostile_inputs_leave_the_demands_alone():
    shaper = TecsShaper(_params().get, AF)
    target = FlightTarget(40.0, 5100.0)
    trim = trim_level(AF, 40.0, 5100.0, 0.2)
    x = list(trim_level(AF, 40.0, 4900.0, 0.2).state)
    shaper.shape(x, target, trim, 0.0)
    before = shaper.sample
    for bad_x, bad_t in (([math.nan, *x[1:]], 0.01), ([*x[:4], math.inf], 0.01), (x, math.nan), (x, math.inf)):
        assert shaper.shape(bad_x, target, trim, bad_t) is bad_x
        assert shaper.sample is before
    assert shaper.shape(x, None, trim, 0.01) is x and shaper.shape(x, target, None, 0.01) is x
    cmd = ActuatorCommand(math.nan, math.nan, math.nan)
    assert math.isnan(shaper.feed_forward(cmd, 0.0).elevator_rad)  # the saturation stage replaces it
    # time going backwards (a new plant run) starts the demands afresh from the state
    shaper.shape(x, target, trim, 5.0)
    shaper.shape(x, target, trim, 0.0)
    assert shaper.restarts == 2 and shaper.sample.x_ref[4] == x[4]


def test_a_parameter_change_applies_at_the_next_step():
    """The shaper keeps its limits between steps, and takes a changed parameter at once."""
    p = _params()
    shaper = TecsShaper(p.get, AF)
    target = FlightTarget(40.0, 5000.0)
    trim = trim_level(AF, 40.0, 5000.0, 0.2)
    low = [40.0, trim.alpha_rad, trim.alpha_rad, 0.0, 4950.0]  # 50 m below: the demand climbs from here
    shaper.shape(low, target, trim, 0.0)
    seen = shaper.shape(low, target, trim, DT)
    assert seen[4] == pytest.approx(5000.0, abs=1e-3)  # a demand that starts at the state: no error yet
    p.set("TECS_CLMB_MAX", 1.0)
    for k in range(2, 400):
        shaper.shape(low, target, trim, k * DT)
    assert shaper.sample.climb_rate_m_s == pytest.approx(1.0)  # the new climb limit, not the default 5 m/s
    p.set("ERR_MAX_ALT", 2.0)
    seen = shaper.shape(low, target, trim, 400 * DT)
    assert seen[4] == pytest.approx(5000.0 - 2.0)  # the state's error from the demand, clipped at once


def test_a_reference_sample_made_directly_is_the_dataclass_one():
    values = (1.5, (40.0, 0.2, 0.2, 0.0, 5000.0), (-0.3, 42.0), 0.1, 2.0, 3.0, math.nan, (0.0, 1.0), False, 0.5)
    made, built = reference_sample(*values), ReferenceSample(*values)
    assert type(made) is ReferenceSample
    assert repr(made) == repr(built)
    assert made.x_ref == built.x_ref and made.stall_protection == 0.5
    with pytest.raises(AttributeError):
        made.time_s = 2.0  # frozen as the dataclass is
    with pytest.raises(ValueError):
        reference_sample(*values[:-1])  # every field, or none made


def test_the_shaper_never_reads_the_wall_clock(monkeypatch):
    def boom(*_):
        raise AssertionError("wall clock read")

    shaper = TecsShaper(_params().get, AF)
    target = FlightTarget(45.0, 5100.0)
    trim = trim_level(AF, 45.0, 5100.0, 0.2)
    x = trim_level(AF, 40.0, 4900.0, 0.2).state
    for name in ("time", "monotonic", "perf_counter"):
        monkeypatch.setattr(time, name, boom)
    a = [shaper.shape(x, target, trim, k * DT) for k in range(300)]
    shaper.reset()
    b = [shaper.shape(x, target, trim, k * DT) for k in range(300)]
    assert a == b


def test_ref_mode_selects_the_stage_and_a_switch_starts_the_shaper_afresh():
    p = _params(REF_MODE=1)
    sel = ReferenceSelect(p.get, AF)
    assert isinstance(sel.stage, ErrorClip)
    p.set("REF_MODE", 0)
    assert isinstance(sel.stage, NoShaping)
    p.set("REF_MODE", 2)
    assert sel.stage is sel.tecs
    target, trim = FlightTarget(40.0, 5100.0), trim_level(AF, 40.0, 5100.0, 0.2)
    x = trim_level(AF, 40.0, 4900.0, 0.2).state
    for k in range(100):
        sel.shape(x, target, trim, k * DT)
    assert sel.tecs.sample.x_ref[4] > 4900.0
    p.set("REF_MODE", 1)
    assert sel.shape(x, target, trim, 1.0)[4] == pytest.approx(5100.0 - p.get("ERR_MAX_ALT"))
    p.set("REF_MODE", 2)
    sel.shape(x, target, trim, 1.01)
    assert sel.tecs.sample.x_ref[4] == x[4]  # from the state, not where it was


# --- flights: the equilibrium is the target's --------------------------------------------------------------


def _fly(name: str, controller: str, **changes):
    from dataclasses import replace

    from gcs_tools.scenarios import fly, load_scenario

    s = load_scenario(name)
    return fly(replace(s, **changes) if changes else s, controller, 0, trajectory=True)


def test_a_200_m_climb_follows_the_demands_and_ends_on_the_target():
    r = _fly("climb-descent-200", "lqr_fixed_span_jw")
    m = r.metrics
    assert not m["failed"], m["failure_reason"]
    assert abs(m["final_airspeed_error_m_s"]) < 0.05 and abs(m["final_alt_error_m"]) < 0.3
    assert m["min_airspeed_m_s"] > 39.0  # no trading of airspeed for height on the way up
    assert m["time_throttle_high_s"] == 0.0  # the energy margin left the throttle room


def test_with_the_shaper_an_airframe_the_autopilot_does_not_know_still_ends_on_the_target():
    """More drag than the autopilot's file: without integral action the fixed-span LQR settles slow (the
    old clipping included); the shaper's integrators bring it to the target."""
    from dataclasses import replace

    from gcs_tools.scenarios import fly, load_scenario

    s = replace(load_scenario("span-jam-0.2"), duration_s=90.0).with_airframe("more-drag")
    off = fly(s, "lqr_fixed_span_jw", 0).metrics
    on = fly(replace(s, reference="shape"), "lqr_fixed_span_jw", 0).metrics
    assert abs(off["final_airspeed_error_m_s"]) > 0.3
    assert abs(on["final_airspeed_error_m_s"]) < 0.05 and abs(on["final_alt_error_m"]) < 0.3


def test_integrators_leave_a_gusts_large_error_alone_and_the_seen_error_is_bounded():
    shaper = TecsShaper(_params().get, AF)
    target, trim = FlightTarget(40.0, 5000.0), trim_level(AF, 40.0, 5000.0, 0.2)
    shaper.shape(trim.state, target, trim, 0.0)
    x = list(trim.state)
    x[4] -= 30.0  # a downdraft's 30 m: not an offset to integrate
    for k in range(1, 300):
        seen = shaper.shape(x, target, trim, k * DT)
    assert shaper.sample.integrator == (0.0, 0.0)
    assert seen[4] == 5000.0 - _params().get("ERR_MAX_ALT")  # answered as a 10 m error at most


def test_stall_protection_gives_up_the_height_below_the_demand_for_the_airspeed():
    """Slower than the demand by more than TECS_UNDERSPD (low-passed) with the throttle beyond the demands'
    energy budget: the altitude error below the demand is seen less and less, and not at all a TECS_UNDERSPD
    further down; one above the demand is seen as it is. With throttle to spare it is all seen, until the
    airspeed is a whole TECS_UNDERSPD below the protection's start: there it engages whatever the throttle."""
    target, trim = FlightTarget(40.0, 5000.0), trim_level(AF, 40.0, 5000.0, 0.2)

    def seen_after(v: float, dh: float, throttle_pct: float = 100.0, **params) -> tuple[float, float]:
        shaper = TecsShaper(_params(**params).get, AF)
        shaper.shape(trim.state, target, trim, 0.0)  # the demands at rest on the target
        x = list(trim.state)
        x[0], x[4] = v, 5000.0 + dh
        for k in range(1, 1000):  # 10 s: the airspeed's low-pass has settled
            seen = shaper.shape(x, target, trim, k * DT)
            shaper.feed_forward(ActuatorCommand(trim.elevator_rad, throttle_pct, 0.2), k * DT)
        return seen[4] - 5000.0, shaper.sample.stall_protection

    band = _params().get("TECS_UNDERSPD")
    assert seen_after(40.0 - 2.0 * band - 1.0, -30.0) == (pytest.approx(0.0, abs=1e-12), 1.0)
    h, p = seen_after(40.0 - 1.5 * band, -30.0)
    assert p == pytest.approx(0.5, abs=1e-3) and h == pytest.approx(-0.5 * _params().get("ERR_MAX_ALT"), rel=1e-3)
    assert seen_after(40.0 - 0.5 * band, -30.0) == (-_params().get("ERR_MAX_ALT"), 0.0)
    assert seen_after(40.0 - 2.0 * band - 1.0, 3.0)[0] == pytest.approx(3.0, abs=1e-9)  # above: dive on as asked
    assert seen_after(40.0 - 2.0 * band - 1.0, -30.0, TECS_UNDERSPD=0.0) == (-_params().get("ERR_MAX_ALT"), 0.0)
    assert seen_after(40.0 - 1.5 * band, -30.0, throttle_pct=trim.throttle_pct) == (-_params().get("ERR_MAX_ALT"), 0.0)
    assert seen_after(40.0 - 2.0 * band - 1.0, -30.0, throttle_pct=trim.throttle_pct) == (
        pytest.approx(0.0, abs=1e-12),
        1.0,
    )


def test_stall_protection_opens_the_throttle_by_its_factor():
    """Engaged, the throttle demand goes the fraction p of the way to THR_MAX (all of it at p = 1); the elevator
    and the span are the controller's, and without the protection the demand is the controller's plus the
    feed-forward."""
    target, trim = FlightTarget(40.0, 5000.0), trim_level(AF, 40.0, 5000.0, 0.2)
    thr_max = _params().get("THR_MAX")
    band = _params().get("TECS_UNDERSPD")

    def demand_after(v: float, **params) -> tuple[ActuatorCommand, float]:
        shaper = TecsShaper(_params(**params).get, AF)
        shaper.shape(trim.state, target, trim, 0.0)
        x = list(trim.state)
        x[0], x[4] = v, 4970.0
        cmd = ActuatorCommand(trim.elevator_rad, 90.0, 0.3)  # beyond the energy budget: the protection may engage
        for k in range(1, 1000):
            shaper.shape(x, target, trim, k * DT)
            out = shaper.feed_forward(cmd, k * DT)
        return out, shaper.sample.stall_protection

    full, p = demand_after(40.0 - 2.0 * band - 1.0)
    assert p == 1.0 and full.throttle_pct == thr_max
    half, p = demand_after(40.0 - 1.5 * band)
    assert p == pytest.approx(0.5, abs=1e-3)
    off, p0 = demand_after(40.0 - 1.5 * band, TECS_UNDERSPD=0.0)
    assert p0 == 0.0 and off.throttle_pct < thr_max
    assert half.throttle_pct == pytest.approx(off.throttle_pct + p * (thr_max - off.throttle_pct), rel=1e-12)
    assert (half.elevator_rad, half.xi) == (off.elevator_rad, off.xi) == (full.elevator_rad, full.xi)


@pytest.mark.slow
def test_severe_turbulence_no_longer_stalls_the_fixed_span_lqr():
    """A lasting downdraft (14 m/s for seconds, throttle at 100 %): holding the height traded the airspeed down
    to alpha 0.39 rad (the model's 0.35 limit); the stall protection lets the height go first."""
    from dataclasses import replace

    from gcs_tools.scenarios import fly, load_scenario

    s = load_scenario("turbulence-severe")
    on = fly(s, "lqr_fixed_span", 0).metrics
    off = fly(replace(s, vehicle_params=(("TECS_UNDERSPD", 0.0),)), "lqr_fixed_span", 0).metrics
    assert not on["failed"], on["failure_reason"]
    assert on["stall_margin_rad"] > 0.0
    assert off["failed"] and off["failure_reason"].startswith("stall")


@pytest.mark.slow
def test_severe_turbulence_keeps_the_span_design_above_the_airspeed_floor():
    """Seed 3: seconds at 34 m/s and 17 m low with a part throttle (the law sees clipped errors), then a
    tailwind gust of 8 m/s: before the protection engaged whatever the throttle and opened it, the airspeed
    fell to 28.7 m/s, more than 1 m/s below AIRSPEED_MIN."""
    from gcs_tools.scenarios import fly, load_scenario

    m = fly(load_scenario("turbulence-severe"), "lqr_span_input", 3).metrics
    assert not m["failed"], m["failure_reason"]
    assert m["min_airspeed_m_s"] > _params().get("AIRSPEED_MIN")
