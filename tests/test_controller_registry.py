"""The controller protocol and registry: every controller against the protocol, every kind of spec, bad specs.

Guards: a controller the vehicle would probe for a method it lacks (a new built-in or an outside class
without ``refresh``); an outside spec that crashes a process instead of one line and exit 2; CTRL_TYPE -1
flying nothing; a getattr/hasattr on a controller creeping back into the code that drives them.
"""

from __future__ import annotations

import ast
import math
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import (
    EXTERNAL_CTRL_TYPE,
    REGISTRY,
    Controller,
    ControllerContext,
    ControllerRegistry,
    FlightTarget,
    build,
    controller_for_params,
    missing_members,
    resolve,
)
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.mission import MissionStore
from autopilot.params import CONTROLLERS, ParamStore
from autopilot.status import GUIDED
from autopilot.vehicle import Vehicle
from morph_core.airframe import load_airframe
from morph_core.errors import ConfigurationError, ControllerSpecError, ModelUnusableError, TrimError
from morph_core.simlink import ActuatorCommand
from morph_core.trim import TrimPoint

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = f"{ROOT / 'examples' / 'pid_controller.py'}:CascadedPd"
TARGET = FlightTarget(40.0, 5000.0)


@pytest.fixture(scope="module")
def design():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


def context(design, model, **values) -> ControllerContext:
    params = ParamStore(None)
    for name, value in {"ADP_PRE": 2, "ADP_PRE_PTS": 4, **values}.items():  # a short ADP pre-convergence
        params.set(name, value)
    return ControllerContext.from_params(params.get, design, model)


@pytest.mark.parametrize(
    "spec", [*REGISTRY.names(), EXAMPLE, "outside_controllers:HoldTrim", "outside_controllers:make_hold_trim"]
)
def test_every_controller_implements_the_protocol(design, model, spec):
    c = build(spec, context(design, model))
    assert isinstance(c, Controller) and missing_members(c) == []
    assert isinstance(c.name, str) and c.name and isinstance(c.uses_model, bool)
    trim = c.set_target(TARGET)
    assert isinstance(trim, TrimPoint) and c.trim == trim
    c.set_lockstep(True)
    x = np.array(trim.state)
    assert c.solve_check(x) == ""  # every controller solves at its own trim
    cmd = c.command(x)
    assert isinstance(cmd, ActuatorCommand) and all(map(math.isfinite, (cmd.elevator_rad, cmd.throttle_pct, cmd.xi)))
    assert c.refresh() is None
    stats = c.stats()
    assert isinstance(stats, dict) and stats["controller"] == c.name
    c.set_model(model)  # the same model: every controller takes it
    assert c.trim is not None


def test_the_builtins_are_the_ctrl_type_table():
    assert REGISTRY.names()[: len(CONTROLLERS)] == CONTROLLERS
    for value, name in enumerate(CONTROLLERS):
        reg = REGISTRY.for_ctrl_type(value)
        assert (reg.spec, reg.ctrl_type, reg.origin) == (name, value, "built-in")
        assert resolve(name) is reg
    with pytest.raises(ConfigurationError):
        REGISTRY.for_ctrl_type(len(CONTROLLERS))


def test_a_module_path_and_a_file_path_resolve(design, model):
    reg = resolve("outside_controllers:HoldTrim")
    assert reg.ctrl_type is None and reg.spec == "outside_controllers:HoldTrim"
    relative = resolve("examples/pid_controller.py:CascadedPd") if Path.cwd() == ROOT else resolve(EXAMPLE)
    assert relative.spec == EXAMPLE  # a file spec becomes absolute: a child resolves it anywhere
    assert build(relative, context(design, model)).name == "cascaded_pd"


def test_an_entry_point_of_an_installed_distribution_resolves(tmp_path, monkeypatch, design, model):
    dist = tmp_path / "outside_ctl-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: outside-ctl\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[morph_sitl.controllers]\nhold_trim = outside_controllers:HoldTrim\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "hold_trim" in REGISTRY.entry_point_names()
    reg = resolve("hold_trim")
    assert reg.origin == "entry point of outside-ctl" and reg.spec == "hold_trim"
    assert build("hold_trim", context(design, model)).name == "hold_trim"


@pytest.mark.parametrize(
    "spec, why",
    [
        ("", "empty controller spec"),
        ("nosuch", "unknown controller 'nosuch'"),
        ("no_such_module_anywhere:Foo", "no module named 'no_such_module_anywhere'"),
        ("outside_controllers:Missing", "has no 'Missing'"),
        ("outside_controllers:NotAController", "not a controller: the class lacks set_target, command"),
        ("outside_controllers:NoCommand", "lacks command"),
        ("outside_controllers:NOT_CALLABLE", "neither a class nor a factory"),
        ("/no/such/dir/ctl.py:Foo", "no file /no/such/dir/ctl.py"),
        (":Foo", "give module:Class"),
    ],
)
def test_a_spec_that_names_no_controller_is_one_error(spec, why):
    with pytest.raises(ControllerSpecError, match="^[^\n]*$") as err:
        resolve(spec)
    assert why in str(err.value)


@pytest.mark.parametrize(
    "spec, why",
    [
        ("outside_controllers:RaisesOnBuild", "building it raised RuntimeError: refuses to be built"),
        ("outside_controllers:makes_nothing", "made a int, which is not a controller: it lacks name"),
    ],
)
def test_a_factory_that_fails_or_makes_no_controller_is_one_error(design, model, spec, why):
    with pytest.raises(ControllerSpecError) as err:
        build(spec, context(design, model))
    assert why in str(err.value)


def test_a_builtin_keeps_its_own_error(design):
    """A built-in's MorphError passes the registry unchanged: one kind of error per failure."""
    defaults = ParamStore(None)
    zero_r = ControllerContext(lambda n: 0.0 if n == "LQR_R_ELEV" else defaults.get(n), context(design, None).trims)
    with pytest.raises(ConfigurationError, match="R > 0"):
        build("lqr_fixed_span", zero_r)
    with pytest.raises(ModelUnusableError, match="lqr_learned needs a learned model"):
        build("lqr_learned", context(design, None))


def test_ctrl_type_minus_one_flies_the_controller_named_at_start(design, model):
    ctx = context(design, model, CTRL_TYPE=EXTERNAL_CTRL_TYPE)
    with pytest.raises(ConfigurationError, match="none was named"):
        controller_for_params(ctx)
    assert controller_for_params(ctx, resolve(EXAMPLE)).name == "cascaded_pd"
    assert controller_for_params(context(design, model, CTRL_TYPE=0), resolve(EXAMPLE)).name == "lqr_fixed_span"


def test_names_register_once():
    registry = ControllerRegistry()
    registry.register("mine", lambda ctx: None)
    for bad in ("mine", "", "a:b"):
        with pytest.raises(ConfigurationError):
            registry.register(bad, lambda ctx: None)


def test_the_vehicle_flies_an_outside_controller_in_process(design, model):
    """The example, named at start, flown by the vehicle's own step: GUIDED to the paper's target."""
    from sitl_plant import DEFAULT_AIRFRAME as PLANT_AIRFRAME
    from sitl_plant import data_path as plant_data
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings

    params = ParamStore(None)
    params.set("CTRL_TYPE", EXTERNAL_CTRL_TYPE)
    v = Vehicle(design, params, MissionStore(None), model=model, external=resolve(EXAMPLE))
    assert v.controller.name == "cascaded_pd"
    plant = Plant(load_airframe(plant_data(PLANT_AIRFRAME)), load_settings(None))
    v.on_step(plant.sample(), time.monotonic())
    assert v.set_mode(GUIDED).ok and v.change_speed(40.0).ok and v.change_altitude(5000.0).ok
    assert v.arm().ok, v.prearm_failure()
    for _ in range(3000):
        plant.set_demand(v.on_step(plant.sample(), time.monotonic()))
        v.after_command()
        plant.step()
    s = v.state
    assert abs(s.airspeed_m_s - 40.0) < 0.3 and abs(s.alt_m - 5000.0) < 1.0
    params.set("CTRL_TYPE", CONTROLLERS.index("lqr_fixed_span"))  # switched away and back, in flight
    assert v.controller.name == "lqr_fixed_span"
    params.set("CTRL_TYPE", EXTERNAL_CTRL_TYPE)
    assert v.controller.name == "cascaded_pd" and v.controller.trim is not None


def test_without_an_outside_controller_ctrl_type_minus_one_leaves_the_vehicle_unarmable(design, model):
    params = ParamStore(None)
    params.set("CTRL_TYPE", EXTERNAL_CTRL_TYPE)
    v = Vehicle(design, params, MissionStore(None), model=model)
    assert v.controller is None and "none was named" in v.slot.error
    with pytest.raises(TrimError, match="no controller"):
        v.pipeline.set_target(TARGET)


def _probes(source: str, where: str) -> list[str]:
    """getattr/hasattr calls whose object is a controller (by its name) in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr"):
            target = ast.unparse(node.args[0]).lower() if node.args else ""
            if any(word in target for word in ("controller", "ctl", "ctrl")):
                found.append(f"{where}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_nothing_probes_a_controller_for_what_it_has():
    """The protocol says what every controller has; only its own check (base.missing_members) looks."""
    protocol_check = ROOT / "autopilot" / "controllers" / "base.py"
    files = [
        p
        for d in ("autopilot", "gcs_tools", "morph_core", "sitl_plant", "examples")
        for p in (ROOT / d).rglob("*.py")
        if p != protocol_check
    ]
    assert len(files) > 50
    assert [f for p in files for f in _probes(p.read_text(), str(p.relative_to(ROOT)))] == []
    assert _probes("trim = getattr(self.v.controller, 'trim', None)", "x")  # the scan sees one where there is one


def test_the_launcher_passes_a_spec_on_in_a_form_a_child_resolves(monkeypatch):
    """morph-gcs sitl --controller and Sitl(controller=...) resolve first, then hand the canonical spec on."""
    from gcs_tools.sitl.commands import add_commands
    from gcs_tools.sitl.stack import controller_args

    monkeypatch.chdir(ROOT)
    assert controller_args("examples/pid_controller.py:CascadedPd") == ["--controller", EXAMPLE]
    assert controller_args("adp") == ["--controller", "adp"]
    with pytest.raises(ControllerSpecError):
        controller_args("nosuch")
    import argparse

    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    assert parser.parse_args(["sitl", "--controller", "examples/pid_controller.py:CascadedPd"]).controller == EXAMPLE


def test_crossed_throttle_limits_do_not_unbuild_the_controller(design, model):
    """THR_MIN above THR_MAX is a setting the saturation handles (the maximum wins); a controller rebuild
    under it (any controller parameter changed) must still give a controller."""
    params = ParamStore(None)
    params.set("THR_MAX", 50.0)
    params.set("THR_MIN", 60.0)
    v = Vehicle(design, params, MissionStore(None), model=model)
    params.set("LQRS_R_SPAN", 300.0)
    assert v.controller is not None, v.slot.error
    assert v.pipeline.saturation.apply(ActuatorCommand(0.0, 10.0, 0.2)).throttle_pct == 50.0
