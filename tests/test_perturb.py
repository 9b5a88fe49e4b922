"""Airframe variants: seeded and named, written as files the loader and the plant take, bad input refused."""

from __future__ import annotations

import json
import math

import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from gcs_tools import cli as gcs_cli
from morph_core.airframe import AERO_COEFFICIENTS, load_airframe
from morph_core.perturb import CASES, PerturbError, airframe_toml, perturb
from morph_core.trim import trim_level
from sitl_plant import cli as plant_cli

NOMINAL = load_airframe(data_path(DEFAULT_AIRFRAME))


def test_seeded_variant_within_bounds_and_repeatable():
    a, b, c = perturb(NOMINAL, seed=3), perturb(NOMINAL, seed=3), perturb(NOMINAL, seed=4)
    assert a.airframe == b.airframe and a.factors == b.factors
    assert a.factors != c.factors
    for key in AERO_COEFFICIENTS:
        fc, fx = a.factors[key]
        assert 0.75 <= fc <= 1.25 and 0.75 <= fx <= 1.25
        nom, var = NOMINAL.aero[key], a.airframe.aero[key]
        assert var.const == pytest.approx(nom.const * fc) and var.xi == pytest.approx(nom.xi * fx)
        assert (var.h_km, var.mach) == (nom.h_km, nom.mach)  # only const and xi move
    assert 0.9 <= a.mass_factor <= 1.1
    assert a.airframe.mass_kg == pytest.approx(NOMINAL.mass_kg * a.mass_factor)
    assert a.airframe.Iy_kg_m2 == NOMINAL.Iy_kg_m2 and a.airframe.wing_area_m2 == NOMINAL.wing_area_m2
    # scale 0 is the nominal aircraft
    zero = perturb(NOMINAL, seed=3, scale=0.0, mass_scale=0.0).airframe
    assert zero.aero == NOMINAL.aero and zero.mass_kg == NOMINAL.mass_kg


@pytest.mark.parametrize("case", list(CASES))
def test_named_cases(case):
    v = perturb(NOMINAL, case=case)
    factors, mass, _ = CASES[case]
    assert v.mass_factor == mass
    for key in AERO_COEFFICIENTS:
        assert v.factors[key] == factors.get(key, (1.0, 1.0))
    assert perturb(NOMINAL, case=case, seed=9).airframe == v.airframe  # a case ignores the seed


def test_file_round_trip_is_exact(tmp_path):
    v = perturb(NOMINAL, seed=11)
    path = tmp_path / "v.toml"
    path.write_text(airframe_toml(v))
    back = load_airframe(path)
    assert back.aero == v.airframe.aero
    assert back.mass_kg == v.airframe.mass_kg and back.name == v.airframe.name
    # the trim of the file is the trim of the variant, to rounding
    t1, t2 = trim_level(back, 40.0, 5000.0, 0.2), trim_level(v.airframe, 40.0, 5000.0, 0.2)
    assert t1.alpha_rad == t2.alpha_rad and t1.throttle_pct == t2.throttle_pct


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"case": "no-such-case"}, "unknown case"),
        ({"seed": -1}, "seed"),
        ({"seed": None}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"seed": True}, "seed"),
        ({"seed": 1, "scale": -0.1}, "scale"),
        ({"seed": 1, "scale": math.nan}, "scale"),
        ({"seed": 1, "scale": math.inf}, "scale"),
        ({"seed": 1, "scale": 1.5}, "scale"),
        ({"seed": 1, "scale": "x"}, "scale"),
        ({"seed": 1, "mass_scale": 0.95}, "mass scale"),
    ],
)
def test_bad_settings_refused(kw, match):
    with pytest.raises(PerturbError, match=match):
        perturb(NOMINAL, **kw)


def test_cli_writes_a_file_the_plant_flies(tmp_path, capsys):
    out = tmp_path / "v.toml"
    assert gcs_cli.main(["airframe", "perturb", "--seed", "2", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["out"] == str(out) and "trim" in report
    assert report["mass_factor"] == pytest.approx(perturb(NOMINAL, seed=2).mass_factor)
    assert (
        plant_cli.main(
            ["--airframe", str(out), "trim", "--airspeed", "40", "--altitude", "5000", "--xi", "0.2", "--json"]
        )
        == 0
    )
    plant = json.loads(capsys.readouterr().out)
    assert plant["alpha_rad"] == pytest.approx(report["trim"]["alpha_rad"], abs=1e-12)


def test_cli_reports_no_trim_without_failing(tmp_path, capsys):
    out = tmp_path / "v.toml"
    assert gcs_cli.main(["airframe", "perturb", "--case", "more-drag", "--out", str(out), "--airspeed", "5"]) == 0
    line = capsys.readouterr().out
    assert "no trim" in line and out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["airframe", "perturb", "--out", "x.toml"],  # neither seed nor case
        ["airframe", "perturb", "--case", "nope", "--out", "x.toml"],
        ["airframe", "perturb", "--seed", "-3", "--out", "x.toml"],
        ["airframe", "perturb", "--seed", "1", "--scale", "-0.2", "--out", "x.toml"],
        ["airframe", "perturb", "--seed", "1", "--scale", "nan", "--out", "x.toml"],
        ["airframe", "perturb", "--seed", "1", "--scale", "3", "--out", "x.toml"],
        ["airframe", "perturb", "--seed", "1", "--mass-scale", "inf", "--out", "x.toml"],
        ["airframe", "perturb", "--seed", "1"],  # no --out
    ],
)
def test_cli_bad_arguments_one_line(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(tmp_path)
    try:
        code = gcs_cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    assert code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    assert not (tmp_path / "x.toml").exists()


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"\x00\xff garbage",
        b"name = 'x'\n[mass]\nmass_kg = 3\n",
        b"[mass]\nmass_kg = { value = nan, unit = 'kg', source = 's' }\n",
    ],
)
def test_cli_bad_base_file(tmp_path, monkeypatch, capsys, content):
    monkeypatch.chdir(tmp_path)
    base = tmp_path / "base.toml"
    base.write_bytes(content)
    assert gcs_cli.main(["airframe", "perturb", "--seed", "1", "--base", str(base), "--out", "x.toml"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("morph-gcs: error:")
    assert not (tmp_path / "x.toml").exists()


def test_cli_out_is_a_directory(tmp_path, capsys):
    assert gcs_cli.main(["airframe", "perturb", "--seed", "1", "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
