"""Scenarios as data: the shipped files, the loader's one-line errors on hostile files, the mission that
carries the target sequence on the vehicle's clock, and in-process flights that repeat exactly."""

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from autopilot.mission import Home, MissionRunner, Targets
from autopilot.params import ParamStore
from gcs_tools.scenarios import (
    ScenarioError,
    fly,
    load_scenario,
    load_suite,
    mission_items,
    shipped_scenarios,
    shipped_suites,
)
from gcs_tools.scenarios.airframes import load_plant_airframe, plant_airframe
from gcs_tools.scenarios.flight import truth_trims
from gcs_tools.scenarios.scenario import read_scenario_file, settings_text
from morph_core.errors import MorphError
from morph_core.trim import trim_level
from sitl_plant.settings import load_settings

PAPER = """
[scenario]
class = "paper"
reference = "off"
duration_s = { value = 2.0, unit = "s", source = "test" }
[[target]]
time_s = 0.0
airspeed_m_s = 40.0
alt_m = 5000.0
source = "paper Sec. V"
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- the shipped files


def test_every_shipped_scenario_loads_and_every_suite_names_shipped_ones():
    names = shipped_scenarios()
    assert len(names) >= 15 and "paper" in names
    for name in names:
        s = load_scenario(name)
        assert s.name == name and s.targets[0].time_s == 0.0
    assert {"quick", "full"} <= set(shipped_suites())
    full = load_suite("full")
    assert len({s.scenario_class for s in full}) >= 8
    quick = load_suite("quick")
    assert len({s.scenario_class for s in quick}) >= 3 and any(s.wind is not None for s in quick)


@pytest.mark.parametrize("name", shipped_scenarios())
def test_every_target_has_a_trim_and_is_inside_the_vehicle_limits(name):
    s = load_scenario(name)
    p = ParamStore(None)
    limits = {
        k: dict(s.vehicle_params).get(k, p.get(k)) for k in ("AIRSPEED_MIN", "AIRSPEED_MAX", "ALT_MIN", "ALT_MAX")
    }
    af = load_plant_airframe(s.airframe)
    for t, trim in zip(s.targets, truth_trims(s, af)):
        assert limits["AIRSPEED_MIN"] <= t.airspeed_m_s <= limits["AIRSPEED_MAX"]
        assert limits["ALT_MIN"] <= t.alt_m <= limits["ALT_MAX"]
        assert trim.residual < 1e-8 and abs(trim.alpha_rad) < 0.35


@pytest.mark.parametrize("name", shipped_scenarios())
def test_an_initial_state_said_to_be_a_trim_is_one(name):
    s = load_scenario(name)
    i = s.plant.initial
    text = Path(s.source).read_text()
    if "level trim of the plant's airframe" not in text:
        return
    t = trim_level(load_plant_airframe("nominal"), i.airspeed_m_s, i.alt_m, i.span)
    assert i.alpha_rad == pytest.approx(t.alpha_rad, abs=1e-6) and i.theta_rad == i.alpha_rad and i.q_rad_s == 0


def test_the_noise_classes_say_which_reading_is_which():
    sigma = {n: load_scenario(n).plant.noise for n in ("noise-1pct", "noise-30pct", "noise-30pct-variance")}
    assert (
        sigma["noise-1pct"] == load_settings(__import__("sitl_plant").data_path("noise_paper.toml")).noise
    )  # the product's reading of the paper
    assert sigma["noise-30pct"].elevator_rad == pytest.approx(0.3 * 1.4)
    assert sigma["noise-30pct-variance"].elevator_rad ** 2 == pytest.approx(0.3 * 1.4**2, rel=1e-5)
    assert sigma["noise-30pct-variance"].throttle_pct ** 2 == pytest.approx(0.3 * 100.0**2, rel=1e-5)


def test_the_plant_process_reads_back_exactly_the_scenario_settings(tmp_path):
    for name in ("slow-span-lag", "noise-30pct-variance", "speed-step-30-50"):
        s = load_scenario(name).plant
        f = _write(tmp_path, settings_text(s), f"{name}.toml")
        assert load_settings(f) == replace(s, xi_fixed=None)


def test_variants_are_written_once_and_read_as_airframes():
    a, b = plant_airframe("more-drag"), plant_airframe("seed:3")
    assert a.exists() and b.exists() and a != b
    assert plant_airframe("more-drag") == a
    nominal = load_plant_airframe("nominal")
    assert load_plant_airframe("more-drag").aero["CD0"].const == pytest.approx(1.3 * nominal.aero["CD0"].const)


# --------------------------------------------------------------------------- hostile files

HOSTILE = {
    "not toml": "[scenario\nclass = ",
    "not utf-8": b"\xff\xfe\x00garbage".decode("latin-1"),
    "empty": "",
    "unknown section": PAPER + "\n[extra]\nx = 1\n",
    "unknown key": PAPER.replace('class = "paper"', 'class = "paper"\ncolour = "red"'),
    "no class": PAPER.replace('class = "paper"\n', ""),
    "class not a string": PAPER.replace('class = "paper"', "class = 3"),
    "bad name": PAPER.replace('class = "paper"', 'class = "paper"\nname = "../../etc"'),
    "nan duration": PAPER.replace("value = 2.0", "value = nan"),
    "inf duration": PAPER.replace("value = 2.0", "value = inf"),
    "negative duration": PAPER.replace("value = 2.0", "value = -2.0"),
    "huge duration": PAPER.replace("value = 2.0", "value = 1e9"),
    "duration off the step grid": PAPER.replace("value = 2.0", "value = 2.0005"),
    "duration wrong unit": PAPER.replace('unit = "s", source = "test"', 'unit = "min", source = "test"'),
    "duration no source": PAPER.replace(', source = "test"', ""),
    "duration a string": PAPER.replace('{ value = 2.0, unit = "s", source = "test" }', '"2 s"'),
    "no targets": PAPER.split("[[target]]")[0],
    "target not a table": PAPER.split("[[target]]")[0] + "target = [1, 2]\n",
    "target missing alt": PAPER.replace("alt_m = 5000.0\n", ""),
    "target nan": PAPER.replace("airspeed_m_s = 40.0", "airspeed_m_s = nan"),
    "target string": PAPER.replace("airspeed_m_s = 40.0", 'airspeed_m_s = "fast"'),
    "target bool": PAPER.replace("airspeed_m_s = 40.0", "airspeed_m_s = true"),
    "target too slow": PAPER.replace("airspeed_m_s = 40.0", "airspeed_m_s = 10.0"),
    "target too high": PAPER.replace("alt_m = 5000.0", "alt_m = 20000.0"),
    "first target late": PAPER.replace("time_s = 0.0", "time_s = 1.0"),
    "target after the end": PAPER + '[[target]]\ntime_s = 5.0\nairspeed_m_s = 40.0\nalt_m = 5000.0\nsource = "x"\n',
    "targets not increasing": PAPER + '[[target]]\ntime_s = 0.0\nairspeed_m_s = 40.0\nalt_m = 5000.0\nsource = "x"\n',
    "target off the step grid": PAPER
    + '[[target]]\ntime_s = 1.0005\nairspeed_m_s = 40.0\nalt_m = 5000.0\nsource = "x"\n',
    "altitude step too big": PAPER + '[[target]]\ntime_s = 1.0\nairspeed_m_s = 40.0\nalt_m = 6000.0\nsource = "x"\n',
    "target no source": PAPER.replace('source = "paper Sec. V"', ""),
    "plant key unknown": PAPER + '\n[actuators]\nwarp = { value = 1.0, unit = "-", source = "x" }\n',
    "plant value out of range": PAPER
    + '\n[actuators]\nspan_rate_limit_per_s = { value = -1.0, unit = "1/s", source = "x" }\n',
    "plant wrong unit": PAPER + '\n[actuators]\nspan_rate_limit_per_s = { value = 1.0, unit = "rad", source = "x" }\n',
    "noise negative": PAPER + '\n[actuator_noise]\nspan = { value = -0.1, unit = "-", source = "x" }\n',
    "initial nan": PAPER + '\n[initial]\nalt_m = { value = nan, unit = "m", source = "x" }\n',
    "jam out of range": PAPER + '\n[span]\nfixed = { value = 1.5, unit = "-", source = "x" }\n',
    "jam unknown key": PAPER + '\n[span]\nstuck = { value = 0.5, unit = "-", source = "x" }\n',
    "wind two kinds": PAPER + '\n[wind]\nname = "light"\nfile = "x.toml"\n',
    "wind missing file": PAPER + '\n[wind]\nfile = "no-such-wind.toml"\n',
    "wind name path": PAPER + '\n[wind]\nname = "../x"\n',
    "wind settings not a table": PAPER + "\n[wind]\nsettings = 3\n",
    "vehicle unknown param": PAPER + "\n[vehicle]\nNO_SUCH = 1.0\n",
    "vehicle out of range": PAPER + "\n[vehicle]\nELEV_LIMIT = 5.0\n",
    "vehicle wrong type": PAPER + '\n[vehicle]\nELEV_LIMIT = "big"\n',
    "vehicle reserved": PAPER + "\n[vehicle]\nCTRL_TYPE = 1\n",
    "vehicle clip with reference off": PAPER + "\n[vehicle]\nERR_MAX_ALT = 10.0\n",
    "reference unknown": PAPER.replace('reference = "off"', 'reference = "tecs"'),
    "airframe unknown": PAPER.replace('class = "paper"', 'class = "paper"\nairframe = "stealth"'),
    "airframe bad seed": PAPER.replace('class = "paper"', 'class = "paper"\nairframe = "seed:-1"'),
    "xi_e out of range": PAPER.replace(
        'reference = "off"', 'reference = "off"\nxi_e = { value = 2.0, unit = "-", source = "x" }'
    ),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_hostile_scenario_file_is_one_line_naming_the_file(tmp_path, case):
    p = _write(tmp_path, HOSTILE[case])
    with pytest.raises(ScenarioError) as info:
        read_scenario_file(p)
    msg = str(info.value)
    assert "\n" not in msg and str(p) in msg, msg


def test_raw_bytes_are_one_line(tmp_path):
    for data in (b"\xff\xfe\x00\x01garbage", bytes(range(256)), b'[scenario]\nclass = "\xe9"\n'):
        p = tmp_path / "raw.toml"
        p.write_bytes(data)
        with pytest.raises(ScenarioError) as info:
            read_scenario_file(p)
        assert "\n" not in str(info.value)


def test_hostile_paths_and_suites(tmp_path):
    for bad in (tmp_path / "missing.toml", tmp_path):
        with pytest.raises(ScenarioError):
            read_scenario_file(bad)
    with pytest.raises(ScenarioError, match="no shipped scenario"):
        load_scenario("no-such-scenario")
    with pytest.raises(ScenarioError, match="no shipped suite"):
        load_suite("no-such-suite")
    with pytest.raises(ScenarioError, match="holds no"):
        load_suite(tmp_path)
    _write(tmp_path, PAPER, "a.toml")
    _write(tmp_path, PAPER.replace('class = "paper"', 'class = "paper"\nname = "a"'), "b.toml")
    with pytest.raises(ScenarioError, match="two scenarios are named 'a'"):
        load_suite(tmp_path)


def test_the_cli_says_one_line_and_exits_2_on_a_bad_file(tmp_path):
    p = _write(tmp_path, HOSTILE["target nan"])
    for argv in (
        ["scenario", "check", str(p)],
        ["scenario", "fly", str(p)],
        ["scenario", "fly", "paper", "--controller", "no_such_controller"],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "gcs_tools.cli", *argv], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- the flight


def test_each_target_becomes_active_on_its_own_physics_step():
    """The mission run by the vehicle's own MissionRunner, at the physics step times: every target is taken
    on the step of its time_s, neither before nor one step later (the float32 hold ends half a step early)."""
    s = load_scenario("speed-step-30-50")
    items = mission_items(s)
    home = Home(47.0, 8.0, s.plant.initial.alt_m, 0.0)
    runner = MissionRunner(items, home, Targets(1.0, 1.0), alt_accept_m=1000.0)
    active = []
    for k in range(s.steps + 1):
        t = k * s.step_s
        runner.update(t, s.plant.initial.alt_m, 47.0, 8.0)
        active.append((runner.targets.airspeed_m_s, runner.targets.alt_m))
    for target in s.targets:
        k = int(round(target.time_s / s.step_s))
        assert active[k] == (target.airspeed_m_s, target.alt_m)
        if k > 0:
            assert active[k - 1] != active[k]


def test_an_inprocess_flight_repeats_exactly_and_the_seed_only_moves_noise():
    s = replace(load_scenario("noise-5pct"), duration_s=5.0)
    a, b = fly(s, "lqr_span_input", 3), fly(s, "lqr_span_input", 3)
    assert a.metrics == b.metrics
    assert fly(s, "lqr_span_input", 4).metrics["J"] != a.metrics["J"]
    clean = replace(load_scenario("paper"), duration_s=5.0, dispersion=())  # no noise, no dispersion
    assert not clean.seeded
    assert fly(clean, "lqr_span_input", 3).metrics == fly(clean, "lqr_span_input", 4).metrics


def test_the_vehicle_flies_the_paper_scenario_like_the_bare_controller():
    """Reference off: the vehicle's pipeline (mission, targets, saturation) adds nothing to the controller's
    own law, so J is the benchmark's well-known number for fixed-span LQR (4911, README)."""
    r = fly(load_scenario("paper"), "lqr_fixed_span", 0, trajectory=True)
    m = r.metrics
    assert not m["failed"] and m["J"] == pytest.approx(4911, abs=1.0)
    assert len(r.trajectory["time_s"]) == 6001 and r.trajectory["time_s"][-1] == pytest.approx(60.0)
    assert m["J_span_dev"] == 0 and m["J_span_rate"] == 0  # the span never leaves 0.2


def test_a_target_the_controller_cannot_trim_fails_the_flight_at_once():
    """(The learned-model controllers now fly about the airframe file's trim where their model has none, so the
    refusal is tested with an outside controller that has no trim up there.)"""
    r = fly(load_scenario("high-altitude"), "outside_controllers:NoTrimAboveFl260", 0)
    m = r.metrics
    assert m["failed"] and m["failure_reason"].startswith("no trim:") and m["flown_s"] < 10.0


def test_a_plant_without_trim_at_a_target_is_a_failed_flight_with_no_numbers(tmp_path):
    s = replace(
        load_scenario("paper"), targets=(replace(load_scenario("paper").targets[0], alt_m=9000.0, airspeed_m_s=31.0),)
    )
    m = fly(s, "lqr_fixed_span", 0).metrics
    assert m["failed"] and m["failure_reason"].startswith("no trim: the plant") and math.isnan(m["J"])


def test_bad_arguments_raise():
    s = load_scenario("paper")
    from morph_core.errors import MorphError

    for kw in ({"seed": -1}, {"seed": True}, {"seed": 1.5}, {"through": "carrier pigeon"}):
        with pytest.raises(MorphError):
            fly(s, "lqr_fixed_span", **{"seed": 0, **kw})
    with pytest.raises(MorphError, match="unknown controller"):
        fly(s, "pid", 0)
    assert np.isfinite(fly(replace(s, duration_s=0.5), "lqr_fixed_span", 0).metrics["J"])


# --------------------------------------------------------------------------- wind

INLINE_WIND = (
    PAPER
    + """
[wind.settings.turbulence]
severity = { value = "light", unit = "-", source = "test" }
[[wind.settings.gust]]
axis = { value = "z", unit = "-", source = "test" }
amplitude_m_s = { value = 2.0, unit = "m/s", source = "test" }
start_s = { value = 0.5, unit = "s", source = "test" }
duration_s = { value = 1.0, unit = "s", source = "test \\"quoted\\"" }
"""
)


def test_an_inline_wind_reaches_the_plant_process_as_the_same_wind(tmp_path):
    from gcs_tools.scenarios.wind import wind_file, wind_settings
    from sitl_plant.wind import load_wind

    s = read_scenario_file(_write(tmp_path, INLINE_WIND))
    w = wind_settings(s.wind, s.name)
    assert w.turbulence == "light" and w.gusts[0].amplitude_m_s == 2.0
    path = wind_file(s, tmp_path)
    assert load_wind(path) == w
    assert s.seeded and not replace(load_scenario("gust-1cos"), dispersion=()).seeded
    assert load_scenario("gust-1cos").seeded and load_scenario("paper").seeded  # their [dispersion]
    assert load_scenario("noise-1pct").seeded and load_scenario("turbulence-light").seeded


@pytest.mark.parametrize(
    "wind",
    [
        'name = "hurricane"',
        "settings = { storm = 1 }",
        'settings = { turbulence = { severity = { value = "apocalyptic", unit = "-", source = "x" } } }',
    ],
)
def test_a_wind_the_plant_refuses_is_refused_when_the_scenario_is_read(tmp_path, wind):
    with pytest.raises(ScenarioError, match=r"\[wind\]") as info:
        read_scenario_file(_write(tmp_path, PAPER + f"\n[wind]\n{wind}\n"))
    assert "\n" not in str(info.value)


def test_a_steady_headwind_leaves_the_air_relative_flight_as_in_still_air():
    still, windy = (replace(load_scenario(n), duration_s=10.0) for n in ("paper", "headwind"))
    a, b = fly(still, "lqr_span_input", 0, trajectory=True), fly(windy, "lqr_span_input", 0, trajectory=True)
    assert b.metrics["J"] == pytest.approx(a.metrics["J"], rel=1e-6)
    assert (b.trajectory["wind_x_m_s"] == -8.0).all() and (a.trajectory["wind_x_m_s"] == 0.0).all()
    assert b.trajectory["track_m"][-1] == pytest.approx(a.trajectory["track_m"][-1] - 80.0, rel=1e-3)


def test_turbulence_repeats_per_seed_and_not_settling_in_it_is_no_failure():
    s = replace(load_scenario("turbulence-moderate"), duration_s=10.0)
    a, b, c = fly(s, "lqr_fixed_span", 1), fly(s, "lqr_fixed_span", 1), fly(s, "lqr_fixed_span", 2)
    assert a.metrics == b.metrics and a.metrics["J"] != c.metrics["J"]
    cols = dict(a.trajectory or fly(s, "lqr_fixed_span", 1, trajectory=True).trajectory)
    cols["alt_m"] = cols["alt_m"] + 5.0  # 5 m off to the end: never in the band
    from gcs_tools.scenarios.metrics import extract

    trims = truth_trims(s, load_plant_airframe(s.airframe))
    m = extract(cols, s, trims)
    assert math.isnan(m["settle_time_s"]) and not m["failed"]
    assert extract(cols, replace(s, wind=None), trims)["failure_reason"].startswith("not settled")


def test_an_outside_controller_is_flown_by_spec():
    """A registry spec that is no row (here a file:Class) is flown by the vehicle with CTRL_TYPE -1."""
    from pathlib import Path

    spec = f"{Path(__file__).resolve().parents[1] / 'examples' / 'pid_controller.py'}:CascadedPd"
    s = replace(load_scenario("paper"), duration_s=20.0)
    r = fly(s, spec, 0)
    assert r.controller == spec and r.metrics["flown_s"] == pytest.approx(20.0)
    assert r.metrics["J"] > 0
    assert not r.metrics["failure_reason"].startswith(("no controller", "control step", "diverged"))
    with pytest.raises(MorphError, match="unknown controller"):
        fly(s, "no_such_module:Nothing", 0)


def test_the_excitation_is_seeded_by_the_cell(tmp_path):
    s = replace(
        read_scenario_file(_write(tmp_path, PAPER + "\n[vehicle]\nEXC_ELEV = 0.01\nEXC_THR = 2.0\n")), duration_s=3.0
    )
    assert s.seeded
    a, b = fly(s, "lqr_fixed_span", 5), fly(s, "lqr_fixed_span", 6)
    assert a.metrics["J"] != b.metrics["J"] and fly(s, "lqr_fixed_span", 5).metrics == a.metrics
    with pytest.raises(MorphError, match="EXC_SEED"):
        fly(s, "lqr_fixed_span", 2_000_000)
    assert fly(replace(load_scenario("paper"), duration_s=1.0), "lqr_fixed_span", 2_000_000).metrics["flown_s"] == 1.0
