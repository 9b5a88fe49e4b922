"""The learned model's own trim: an equilibrium of the model, its Jacobians, refusals with the reason."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import FlightTarget
from autopilot.learned_trim import LearnedTrimCache, learned_linearize, learned_trim_level
from autopilot.learning.bundle import unpack_bundle
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.mission import MissionStore
from autopilot.params import CONTROLLERS, ParamStore
from autopilot.trim_cache import TrimCache, TrimSource
from autopilot.vehicle import Vehicle, build_controller
from morph_core.airframe import load_airframe
from morph_core.errors import TrimError
from morph_core.longitudinal import control_matrix
from morph_core.trim import linearize

TARGET = (40.0, 5000.0, 0.2)


@pytest.fixture(scope="module")
def airframe():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


class Shifted:
    """A learned model whose V' row is lower by ``dv`` m/s^2 everywhere (the aircraft has more drag than
    the file), or NaN from ``nan_above`` m/s up: what a model learned on another plant might be."""

    def __init__(self, base, dv: float = 0.0, nan_above: float = math.inf):
        self.base, self.dv, self.nan_above = base, dv, nan_above

    def drift(self, x, xi):
        f = np.array(self.base.drift(x, xi), dtype=float)
        f[..., 0] -= self.dv
        bad = np.asarray(x)[..., 0] >= self.nan_above
        f[bad] = np.nan
        return f

    def drift_jacobian(self, x, xi):
        return self.base.drift_jacobian(x, xi)

    def drift_span_derivative(self, x, xi):
        return self.base.drift_span_derivative(x, xi)


def residual(model, af, trim):
    x, u = np.array(trim.state), np.array(trim.inputs)
    return model.drift(x, trim.xi) + np.array(control_matrix(af, x)) @ u


def test_trim_is_an_equilibrium_of_the_learned_model(model, airframe):
    for V, h, xi in (TARGET, (35.0, 4900.0, 0.0), (50.0, 5100.0, 1.0), (45.0, 5000.0, 0.5)):
        t = learned_trim_level(model, airframe, V, h, xi)
        r = residual(model, airframe, t)
        assert np.max(np.abs(r)) < 1e-9, r
        assert t.theta_rad == t.alpha_rad and t.state[3] == 0.0  # level: gamma = 0, q = 0
        # on the aircraft it was trained on, the model trims where the file does, to its error
        a = linearize(airframe, V, h, xi).trim
        assert abs(t.alpha_rad - a.alpha_rad) < 2e-3 and abs(t.throttle_pct - a.throttle_pct) < 0.5


def test_jacobians_are_the_learned_models(model, airframe):
    lin = learned_linearize(model, airframe, *TARGET)
    x, u, xi = np.array(lin.trim.state), np.array(lin.trim.inputs), TARGET[2]

    def F(xv, uv, s):
        return model.drift(xv, s) + np.array(control_matrix(airframe, xv)) @ uv

    h = 1e-6 * np.maximum(1.0, np.abs(x))
    A_fd = np.column_stack([(F(x + e, u, xi) - F(x - e, u, xi)) / (2 * hj) for e, hj in zip(np.diag(h), h)])
    np.testing.assert_allclose(lin.A, A_fd, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(lin.B, np.array(control_matrix(airframe, x)), rtol=1e-12)
    B_xi_fd = (F(x, u, xi + 1e-4) - F(x, u, xi - 1e-4)) / 2e-4
    np.testing.assert_allclose(lin.B_xi[:, 0], B_xi_fd, rtol=1e-6, atol=1e-9)


def test_a_different_aircraft_trims_elsewhere(model, airframe):
    nominal = learned_trim_level(model, airframe, *TARGET)
    dragged = learned_trim_level(Shifted(model, dv=0.3), airframe, *TARGET)
    assert np.max(np.abs(residual(Shifted(model, dv=0.3), airframe, dragged))) < 1e-9
    # 0.3 m/s^2 more deceleration is bought back with thrust: m dv / (T cos alpha), within the coupling
    dthr = 0.3 * airframe.mass_kg / (airframe.thrust_per_pct_N * math.cos(nominal.alpha_rad))
    assert dragged.throttle_pct - nominal.throttle_pct == pytest.approx(dthr, rel=0.1)


@pytest.mark.parametrize(
    "target, match",
    [
        ((70.0, 8000.0, 0.2), "learned model has no level-flight trim"),  # far outside the data
        ((40.0, 5000.0, math.nan), "must be finite"),
        ((-1.0, 5000.0, 0.2), "airspeed must be positive"),
        ((40.0, 5000.0, 1.5), "xi must be in"),
    ],
)
def test_no_trim_is_refused_with_the_reason(model, airframe, target, match):
    with pytest.raises(TrimError, match=match):
        learned_linearize(model, airframe, *target)


def test_non_finite_model_is_no_trim(model, airframe):
    with pytest.raises(TrimError, match="no level-flight trim"):
        learned_trim_level(Shifted(model, nan_above=0.0), airframe, *TARGET)
    with pytest.raises(TrimError, match="no level-flight trim"):  # a drag no throttle overcomes
        learned_trim_level(Shifted(model, dv=30.0), airframe, *TARGET)


def test_caches_share_one_interface(model, airframe):
    for src in (TrimCache(airframe), LearnedTrimCache(model, airframe)):
        assert isinstance(src, TrimSource)
        assert src.get(*TARGET) is src.get(40.001, 5000.001, 0.2)  # cached on the rounded target
    af = TrimCache(airframe)
    assert af.with_model(model) is af
    other = LearnedTrimCache(model, airframe).with_model(Shifted(model, dv=0.3))
    assert other.get(*TARGET).trim.throttle_pct > af.get(*TARGET).trim.throttle_pct + 10
    with pytest.raises(TrimError):
        LearnedTrimCache(None, airframe)
    with pytest.raises(TrimError, match="has no drift"):
        LearnedTrimCache(object(), airframe)


def _vehicle(tmp_path, airframe, model, controller, **params):
    p = ParamStore(tmp_path / "params.json")
    p.set("CTRL_TYPE", CONTROLLERS.index(controller))
    for k, v in params.items():
        p.set(k, v)
    v = Vehicle(airframe, p, MissionStore(tmp_path / "mission.json"), model=model)
    return v, v.events


@pytest.mark.parametrize("controller", ["csdre_manifold", "csdre_paper", "adp", "lqr_learned"])
def test_a_target_the_learned_model_cannot_trim_is_flown_about_the_files_trim(tmp_path, airframe, model, controller):
    """Outside the learned model's domain (no level trim at 70 m/s, 8000 m) the learned-model controllers no longer
    refuse the target: they fly about the airframe file's trim there (autopilot.learned_trim.trim_or_file), counted
    in stats()["file_trim_targets"]; a model update is still judged by its own trims (next test)."""
    from autopilot.learned_trim import learned_linearize

    with pytest.raises(TrimError, match="learned model has no level-flight trim"):
        learned_linearize(model, airframe, 70.0, 8000.0, 0.2)
    v, _ = _vehicle(tmp_path, airframe, model, controller, ADP_PRE=2, ADP_PRE_PTS=4)
    assert v.set_target(FlightTarget(40.0, 5000.0)).ok
    ok = v.set_target(FlightTarget(70.0, 8000.0))
    assert ok.ok, ok.reason
    assert v.controller.stats()["file_trim_targets"] == 1
    x_e = np.array(v.controller.trim.state)
    cmd = v.controller.command(x_e)
    assert all(math.isfinite(c) for c in (cmd.elevator_rad, cmd.throttle_pct, cmd.xi))


@pytest.fixture(scope="module")
def untrimmable():
    """The shipped bundle with every a_k tripled: a model update whose trim at the target needs more than
    full elevator (a real bundle, so the game can be built on it)."""
    meta, arrays, _ = unpack_bundle(default_bundle_path().read_bytes())
    return LearnedModel(meta, {**arrays, "a": arrays["a"] * 3.0}, "tripled")


@pytest.mark.parametrize("controller", ["csdre_manifold", "csdre_paper", "lqr_learned", "adp"])
def test_model_update_without_a_trim_here_is_refused(tmp_path, airframe, model, untrimmable, controller):
    v, said = _vehicle(tmp_path, airframe, model, controller, ADP_PRE=2, ADP_PRE_PTS=4)
    assert v.set_target(FlightTarget(40.0, 5000.0)).ok
    trim, sdc = v.controller.trim, getattr(v.controller, "sdc", None)
    assert not v.set_model(untrimmable)
    assert v.model is model and v.controller.trim == trim  # the old model keeps flying
    if sdc is not None:
        assert v.controller.sdc is sdc
    assert any("model unusable" in s and "no level-flight trim" in s for s in said.texts())
    cmd = v.controller.command(np.array(trim.state))
    assert cmd.elevator_rad == pytest.approx(trim.elevator_rad, abs=1e-9)


def test_trim_source_parameter(tmp_path, airframe, model):
    trims = TrimCache(airframe)
    p = ParamStore(tmp_path / "p.json")
    p.set("CTRL_TYPE", CONTROLLERS.index("csdre_manifold"))
    assert build_controller(p, trims, model).trims.kind == "learned"  # the default
    p.set("TRIM_SRC", 0)
    assert build_controller(p, trims, model).trims is trims
    p.set("CTRL_TYPE", CONTROLLERS.index("adp"))
    p.set("TRIM_SRC", 1)
    p.set("ADP_MODEL", 0)  # the airframe model: its trim
    assert build_controller(p, trims, model).trims is trims
    p.set("CTRL_TYPE", CONTROLLERS.index("lqr_span_input"))
    assert build_controller(p, trims, model).trims is trims
    p.set("CTRL_TYPE", CONTROLLERS.index("lqr_learned"))
    p.set("TRIM_SRC", 0)
    assert build_controller(p, trims, model).trims.kind == "learned"  # what it is
    with pytest.raises(Exception, match="needs a learned model"):
        build_controller(p, trims, None)
