"""The unknown-aircraft benchmark: a variant without a trim is a row saying so, the family's summary and
goals, the command's bad input; and one small variant end to end (campaign, training, flights)."""

from __future__ import annotations

import json

import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from gcs_tools import cli as gcs_cli
from gcs_tools.bench import unknown
from morph_core.airframe import AERO_COEFFICIENTS, load_airframe
from morph_core.errors import MorphError
from morph_core.perturb import Variant, apply_factors

NOMINAL = load_airframe(data_path(DEFAULT_AIRFRAME))


def _no_trim_variant(spec, base):
    """A plant with ten times the drag: full throttle cannot hold 40 m/s level."""
    factors = {k: (10.0, 10.0) if k.startswith("CD") else (1.0, 1.0) for k in AERO_COEFFICIENTS}
    return Variant(apply_factors(base, factors, 1.0, "brick"), factors, 1.0, "ten times the drag")


def test_variant_without_a_trim_is_a_row_and_the_bench_goes_on(tmp_path, monkeypatch):
    monkeypatch.setattr(unknown, "variant_of", _no_trim_variant)
    r = unknown.run(["more-drag", "less-lift"], rows=("lqr_fixed_span", "csdre_manifold"))
    assert [v["variant"] for v in r["variants"]] == ["more-drag", "less-lift"]  # both reported
    assert all("no level-flight trim" in v["no_trim"] and "throttle" in v["no_trim"] for v in r["variants"])
    assert r["summary"]["csdre_manifold"]["flown"] == 0
    assert not r["goals"]["csdre_manifold_every_variant"]["met"]
    md = unknown.markdown(r)
    assert md.count("| every | no trim:") == 2
    json.dumps(r)


def _flown(cost, saving, dv, dh):
    return {
        "cost": cost,
        "saving_pct": saving,
        "final_error": {"airspeed_m_s": dv, "alt_m": dh},
        "settle_time_s": 20.0,
        "fallbacks": 0,
    }


def test_summary_and_goals():
    variants = [
        {
            "variant": "a",
            "controllers": {
                "lqr_fixed_span": _flown(5000, 0, -0.6, -0.2),
                "lqr_span_input": _flown(3000, 40, -0.7, -1.4),
                "csdre_manifold": _flown(2400, 52, 0.01, 0.02),
            },
        },
        {
            "variant": "b",
            "controllers": {
                "lqr_fixed_span": _flown(6000, 0, -0.2, -0.8),
                "lqr_span_input": _flown(3500, 41.7, -0.3, -1.0),
                "csdre_manifold": {"no_trim": "the learned model has no trim"},
            },
        },
        {"variant": "c", "no_trim": "no level-flight trim"},
    ]
    rows = ("lqr_fixed_span", "lqr_span_input", "csdre_manifold")
    s = unknown._summary(variants, rows)
    assert s["lqr_span_input"]["cost"] == {"median": 3250, "worst": 3500}
    assert s["lqr_span_input"]["final_error_abs"]["alt_m"] == {"median": pytest.approx(1.2), "worst": 1.4}
    assert s["csdre_manifold"]["flown"] == 1 and s["csdre_manifold"]["no_trim"] == 1
    g = unknown.goals(variants, s)
    assert not g["csdre_manifold_every_variant"]["met"]  # one variant refused: not "every"
    variants[1]["controllers"]["csdre_manifold"] = _flown(2900, 51.7, 0.04, -0.09)
    g = unknown.goals(variants, unknown._summary(variants, rows))
    assert g["csdre_manifold_every_variant"]["met"] and g["csdre_manifold_beats_lqr_span_input_median"]["met"]
    variants[1]["controllers"]["csdre_manifold"] = _flown(2900, 51.7, 0.06, -0.09)  # 0.06 m/s off
    assert not unknown.goals(variants, unknown._summary(variants, rows))["csdre_manifold_every_variant"]["met"]
    unknown.markdown(
        {
            "through": "inprocess",
            "date": "d",
            "machine": {"cpus": 2},
            "minutes_per_span": 1,
            "spans": [0, 1],
            "iterations": 1,
            "polish_iterations": 0,
            "wall_s": 1.0,
            "variants": variants,
            "summary": s,
            "goals": g,
        }
    )


def test_the_floor_goal_takes_the_worst_row_of_every_learned_variant():
    def learned(name, ratios):
        rows = {
            r: {"adapted_max": 0.1 * k, "floor_max": 0.1 * k / k2, "ratio": k2}
            for r, k, k2 in zip(("V", "alpha", "q"), (1, 2, 3), ratios)
        }
        return {
            "variant": name,
            "model": {"held_out_nrmse": {"per_row": rows}},
            "controllers": {"csdre_manifold": _flown(2400, 52, 0.01, 0.02)},
        }

    variants = [learned("a", (1.2, 1.9, 1.5)), learned("b", (1.0, 1.1, 1.3))]
    g = unknown.goals(variants, unknown._summary(variants, ("csdre_manifold",)))["held_out_within_floor"]
    assert g["met"] and g["worst_ratio"] == {"a": 1.9, "b": 1.3}
    variants[1]["model"]["held_out_nrmse"]["per_row"]["q"]["ratio"] = 2.01
    assert not unknown.goals(variants, unknown._summary(variants, ("csdre_manifold",)))["held_out_within_floor"]["met"]
    variants[1]["model"]["held_out_nrmse"]["per_row"]["q"]["ratio"] = None  # a zero floor: no error is within 2x
    g = unknown.goals(variants, unknown._summary(variants, ("csdre_manifold",)))["held_out_within_floor"]
    assert not g["met"] and g["worst_ratio"] == {"a": 1.9, "b": None}
    json.dumps(g, allow_nan=False)  # strict JSON: no Infinity
    del variants[1]["model"]  # a variant without the floor cannot meet it
    assert not unknown.goals(variants, unknown._summary(variants, ("csdre_manifold",)))["held_out_within_floor"]["met"]


def test_a_zero_floor_has_no_ratio_and_an_exact_model_over_it_is_one():
    from autopilot.learning.evaluate import per_row_against_floor

    def span(model, floor):
        return {"nrmse": [model, 0.0, 0.0, 0.0, 0.0], "floor": {"nrmse": [floor, 0.0, 0.0, 0.0, 0.0]}}

    rows = per_row_against_floor({0.2: span(0.02, 0.01), 0.8: span(0.03, 0.01)}, [0])
    assert rows["V"] == {"adapted_max": 0.03, "floor_max": 0.01, "ratio": pytest.approx(3.0)}
    assert per_row_against_floor({0.2: span(0.02, 0.0)}, [0])["V"]["ratio"] is None
    assert per_row_against_floor({0.2: span(0.0, 0.0)}, [0])["V"]["ratio"] == 1.0


@pytest.mark.parametrize("spec", ["nope", "seed:x", "seed:", ""])
def test_bad_family_refused(spec):
    with pytest.raises(MorphError):
        unknown.check_family([spec])
    with pytest.raises(MorphError, match="twice"):
        unknown.check_family(["seed:1", "seed:1"])


@pytest.mark.parametrize(
    "argv",
    [
        ["bench", "unknown", "--family", "nope"],
        ["bench", "unknown", "--family", "seed:-1"],
        ["bench", "unknown", "--family", ","],
        ["bench", "unknown", "--minutes-per-span", "0"],
        ["bench", "unknown", "--train-iterations", "nan"],
        ["bench", "unknown", "--polish", "-1"],
    ],
)
def test_cli_bad_arguments_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        gcs_cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]


@pytest.mark.slow
@pytest.mark.process
def test_one_small_variant_end_to_end(tmp_path):
    """A campaign on the more-drag plant through MAVLink, a quick model, and three rows in process: the
    learned model's trim removes the nominal LQR's offset (the nominal LQR ends 0.6 m/s slow here)."""
    r = unknown.run_variant(
        "more-drag",
        tmp_path,
        0,
        rows=("lqr_fixed_span", "lqr_learned", "csdre_manifold"),
        through="inprocess",
        minutes_per_span=1.5,  # the envelope plan spreads a span's time over three altitude bands
        iterations=300,
        polish=20,
    )
    assert r["samples"] > 10000 and r["trim"]["throttle_pct"] > 50.0  # more drag: more throttle
    c = r["controllers"]
    assert abs(c["lqr_fixed_span"]["final_error"]["airspeed_m_s"]) > 0.3
    for row in ("lqr_learned", "csdre_manifold"):
        assert abs(c[row]["final_error"]["airspeed_m_s"]) < 0.15, (row, c[row])
        assert c[row]["cost"] < 0.7 * c["lqr_fixed_span"]["cost"]


def test_adapt_markdown_and_goal():
    from gcs_tools.bench import adapt

    r = {
        "variant": "more-drag",
        "how": "case more-drag",
        "date": "d",
        "machine": {"cpus": 2},
        "controller": "csdre_manifold",
        "flight_controller": "lqr_fixed_span",
        "adapt_every_s": 10.0,
        "speedup": 4.0,
        "lqr_fixed_span_cost": 5647.0,
        "checkpoints": [
            {
                "t_s": 0.0,
                "cost": 3471.0,
                "saving_pct": 38.5,
                "accepted": 0,
                "refused": 0,
                "as_flown_error": None,
                "final_error": {"airspeed_m_s": -0.77, "alt_m": -1.48},
            },
            {
                "t_s": 60.0,
                "no_trim": "the learned model has no level-flight trim",
                "accepted": 1,
                "refused": 2,
                "as_flown_error": 0.05,
            },
        ],
        "offline": {"cost": 2377.0, "saving_pct": 57.9, "final_error": {"airspeed_m_s": 0.01, "alt_m": -0.03}},
        "goal": {"within_pct": 10.0, "gap_pct": 46.0, "met": False, "after_s": 60.0},
    }
    md = adapt.markdown(r)
    assert "| 60 s | no trim |" in md and "not met" in md and "| 0 s | 3471 |" in md


@pytest.mark.slow
@pytest.mark.process
def test_adapted_flight_hands_back_the_vehicles_models(tmp_path):
    """The shipped model adapting on the more-drag plant: a snapshot of the vehicle's model at each
    checkpoint (a bundle that loads), every verdict recorded. How many updates the vehicle accepts
    depends on how fast the learner runs beside the flight, so it is not asserted."""
    from autopilot.learning.model import LearnedModel
    from gcs_tools.bench import adapt
    from morph_core.perturb import airframe_toml, perturb

    plant = tmp_path / "drag.toml"
    plant.write_text(airframe_toml(perturb(NOMINAL, case="more-drag")))
    snaps, verdicts = adapt.adapted_flight(
        plant, tmp_path, checkpoints_s=(0.0, 15.0, 30.0), speedup=8.0, adapt_every_s=3.0
    )
    assert [s["t_s"] for s in snaps] == [0.0, 15.0, 30.0]
    for s in snaps:
        LearnedModel.from_file(s["path"])
    assert all(isinstance(v["accepted"], bool) and v["reason"] for v in verdicts)
