"""The span's limits in the designs (autopilot/controllers/span_state.py): every span-using controller, in the
span-state form (GAME_SPAN_STATE 1, the default), holds its trim, never asks the span to move faster than its
rate limit (the one measured slower included) nor beyond its travel, flies a pinned span as it is, and the
two-objective option changes the game."""

import math

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import FlightTarget
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.params import CONTROLLERS, ParamStore
from autopilot.trim_cache import TrimCache
from autopilot.vehicle import build_controller
from morph_core.airframe import load_airframe

TARGET = FlightTarget(40.0, 5000.0)
X0 = np.array([35.0, 0.1968, 0.1729, 0.0, 4990.0])  # the paper's x_n(0)
SPAN_USERS = ("lqr_span_input", "lqr_learned", "sdre_coop", "csdre_manifold", "csdre_paper", "adp")
DT = 0.01


@pytest.fixture(scope="module")
def trims():
    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


def build(trims, model, name, **values):
    p = ParamStore(None)
    p.set("CTRL_TYPE", CONTROLLERS.index(name))
    for k, v in values.items():
        p.set(k, v)
    return build_controller(p, trims, model)


def spans(ctl, x, n):
    out = []
    for _ in range(n):
        c = ctl.command(x)
        assert math.isfinite(c.elevator_rad) and math.isfinite(c.throttle_pct)
        out.append(c.xi)
    return np.array(out)


@pytest.mark.parametrize("name", SPAN_USERS)
def test_the_trim_is_held(trims, model, name):
    ctl = build(trims, model, name)
    trim = ctl.set_target(TARGET)
    s = spans(ctl, np.asarray(trim.state), 20)
    assert s == pytest.approx(0.2, abs=2e-3)


@pytest.mark.parametrize("name", SPAN_USERS)
@pytest.mark.parametrize("rate", [0.25, 0.05])
def test_the_span_command_keeps_the_rate_and_the_travel(trims, model, name, rate):
    """From the paper's x_n(0) held (the worst: the error never shrinks), 3 s of commands: every step moves the
    span by at most rate x 10 ms, and it stays in [0, 1]. rate 0.05: the vehicle measured a slow span
    (ACT_SPAN_RATE), so the designs take it."""
    ctl = build(trims, model, name, ACT_SPAN_RATE=rate) if rate != 0.25 else build(trims, model, name)
    ctl.set_target(TARGET)
    s = np.concatenate([[0.2], spans(ctl, X0, 300)])
    assert np.all(np.abs(np.diff(s)) <= rate * DT * (1 + 1e-6) + 1e-12)
    assert np.all((s >= 0.0) & (s <= 1.0))
    assert np.ptp(s) > 0.0 or name == "adp"  # the span is used (adp may fall back to its LQR here)


@pytest.mark.parametrize("name", SPAN_USERS)
def test_a_pinned_span_is_flown_as_it_is(trims, model, name):
    ctl = build(trims, model, name)
    trim = ctl.set_target(FlightTarget(40.0, 5000.0, 0.35))
    assert trim.xi == pytest.approx(0.35)
    s = spans(ctl, X0, 50)
    assert s == pytest.approx(0.35, abs=1e-9)


def test_the_two_objective_game_changes_the_morphing_players_design(trims, model):
    """GAME_OWN_THR > 0: the morphing player also pays for the throttle, so its span moves differently from
    the shared objective's, and the commands stay finite; sdre_coop takes it into the team's throttle weight."""
    shared = build(trims, model, "csdre_manifold")
    own = build(trims, model, "csdre_manifold", GAME_OWN_THR=1.0)
    for c in (shared, own):
        trim = c.set_target(TARGET)
    near = np.asarray(trim.state) + np.array([0.3, 0.0, 0.0, 0.0, 0.5])  # small: the rate limit not reached
    a, b = spans(shared, near, 100), spans(own, near, 100)
    assert np.all(np.isfinite(b)) and not np.allclose(a, b)
    coop0, coop1 = build(trims, model, "sdre_coop"), build(trims, model, "sdre_coop", GAME_OWN_THR=1.0)
    for c in (coop0, coop1):
        c.set_target(TARGET)
    t0 = [coop0.command(X0).throttle_pct for _ in range(5)][-1]
    t1 = [coop1.command(X0).throttle_pct for _ in range(5)][-1]
    assert abs(t1 - coop1.trim.inputs[1]) < abs(t0 - coop0.trim.inputs[1])  # the team spares the throttle


@pytest.mark.parametrize("name", ("lqr_learned", "sdre_coop", "csdre_manifold", "csdre_paper", "adp", "mpc"))
def test_outside_the_learned_models_domain_the_file_trim_is_flown(trims, model, name):
    """At 8700 m the shipped model has no level trim (it needs alpha = 1.02 rad): the learned-model controllers fly
    about the airframe file's trim instead of refusing the target, and count it."""
    ctl = build(trims, model, name)
    trim = ctl.set_target(FlightTarget(45.0, 8700.0))
    file_trim = trims.get(45.0, 8700.0, 0.2).trim
    assert np.allclose(trim.state, file_trim.state) and np.allclose(trim.inputs, file_trim.inputs)
    assert ctl.stats()["file_trim_targets"] == 1
    c = ctl.command(np.asarray(trim.state))
    assert all(map(math.isfinite, (c.elevator_rad, c.throttle_pct, c.xi)))
