"""Airframe files: every value needs the expected unit and a source."""

import tomllib

import pytest

from morph_core.airframe import airframe_from_dict, load_airframe
from morph_core.errors import AirframeError
from sitl_plant import DEFAULT_AIRFRAME, data_path


@pytest.fixture
def doc():
    with open(data_path(DEFAULT_AIRFRAME), "rb") as fh:
        return tomllib.load(fh)


def test_shipped_airframe_is_the_papers(airframe):
    assert airframe.mass_kg == 1247.0
    assert airframe.span_m(0.2) == pytest.approx(12.22, abs=0.01)  # Table I
    assert airframe.span_m(1.0) == pytest.approx(20.36)


def test_wrong_unit_is_refused(doc):
    doc["mass"]["mass_kg"]["unit"] = "lb"
    with pytest.raises(AirframeError, match="mass_kg.*'kg'"):
        airframe_from_dict(doc)


def test_missing_source_is_refused(doc):
    del doc["aero"]["CLa"]["source"]
    with pytest.raises(AirframeError, match="source"):
        airframe_from_dict(doc)


def test_span_dependent_control_derivative_is_refused(doc):
    doc["aero"]["CMde"]["xi"] = 0.1
    with pytest.raises(AirframeError, match="CMde"):
        airframe_from_dict(doc)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(AirframeError, match="not found"):
        load_airframe(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("mass = [")
    with pytest.raises(AirframeError, match="not valid TOML"):
        load_airframe(bad)
