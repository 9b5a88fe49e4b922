"""Former names of public fields (span_ratio, span) still work for one release, warn and name the new one."""

import pickle
import warnings

import pytest

from autopilot.controllers import FlightTarget
from morph_core.simlink import ActuatorCommand, actuator_command


def test_actuator_command_takes_span_ratio_with_a_warning_naming_xi():
    with pytest.warns(DeprecationWarning, match=r"ActuatorCommand\.span_ratio is deprecated: use ActuatorCommand\.xi"):
        old = ActuatorCommand(elevator_rad=-0.1, throttle_pct=42.0, span_ratio=0.35)
    assert old.xi == 0.35
    assert old == ActuatorCommand(-0.1, 42.0, 0.35) == ActuatorCommand(elevator_rad=-0.1, throttle_pct=42.0, xi=0.35)
    assert hash(old) == hash(ActuatorCommand(-0.1, 42.0, 0.35))


def test_actuator_command_reads_span_ratio_with_a_warning_naming_xi():
    cmd = ActuatorCommand(-0.1, 42.0, 0.6)
    with pytest.warns(DeprecationWarning, match=r"use ActuatorCommand\.xi") as record:
        assert cmd.span_ratio == 0.6
    assert record[0].filename == __file__  # the warning points at the caller, not at the library


def test_the_new_name_never_warns_and_a_command_is_what_it_was():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cmd = ActuatorCommand(-0.1, 42.0, 0.6)
        fast = actuator_command(-0.1, 42.0, 0.6)
        assert (cmd.elevator_rad, cmd.throttle_pct, cmd.xi) == (-0.1, 42.0, 0.6)
        assert fast == cmd and hash(fast) == hash(cmd) == hash((-0.1, 42.0, 0.6))
        assert repr(fast) == repr(cmd) == "ActuatorCommand(elevator_rad=-0.1, throttle_pct=42.0, xi=0.6)"
        assert pickle.loads(pickle.dumps(cmd)) == cmd
    with pytest.raises(AttributeError):
        cmd.xi = 0.2  # still frozen
    with pytest.raises(TypeError, match="both xi and span_ratio"):
        ActuatorCommand(-0.1, 42.0, 0.6, span_ratio=0.6)
    with pytest.raises(TypeError, match="'xi'"):
        ActuatorCommand(-0.1, 42.0)


def test_flight_target_takes_and_reads_span_with_a_warning_naming_xi():
    with pytest.warns(DeprecationWarning, match=r"FlightTarget\.span is deprecated: use FlightTarget\.xi"):
        old = FlightTarget(40.0, 5000.0, span=0.5)
    assert old == FlightTarget(40.0, 5000.0, 0.5) and old.xi == 0.5
    with pytest.warns(DeprecationWarning, match=r"use FlightTarget\.xi"):
        assert old.span == 0.5
    with pytest.warns(DeprecationWarning):
        assert FlightTarget(40.0, 5000.0, span=None).xi is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert FlightTarget(40.0, 5000.0).xi is None
        assert hash(FlightTarget(40.0, 5000.0, xi=0.3)) == hash((40.0, 5000.0, 0.3))
    with pytest.raises(TypeError, match="both xi and span"):
        FlightTarget(40.0, 5000.0, 0.3, span=0.3)
