"""The sim-link wire contract: index map, scaling, and unit conversions round-trip."""

import math

import pytest

from morph_core import simlink
from morph_core.simlink import ActuatorCommand, SimState, decode_command, decode_state, encode_command, encode_state


def parse(data: bytes):
    return simlink.new_mavlink(9, 9).parse_buffer(data)


def test_index_map_is_written_once():
    assert simlink.ACTUATOR_CHANNELS == ("elevator", "throttle", "span")
    assert (simlink.ELEVATOR, simlink.THROTTLE, simlink.SPAN) == (0, 1, 2)


def test_command_round_trip_and_scaling():
    mav = simlink.new_mavlink(1, 1)
    cmd = ActuatorCommand(-0.35, 42.5, 0.75)
    (msg,) = parse(encode_command(mav, 1234, cmd, armed=True, lockstep=True))
    assert msg.controls[0] == pytest.approx(-0.5)  # -0.35 rad / 0.7
    assert msg.controls[1] == pytest.approx(0.425)
    assert msg.controls[2] == pytest.approx(0.75)
    wire = decode_command(msg)
    assert wire.lockstep and wire.armed and wire.time_us == 1234
    assert wire.command.elevator_rad == pytest.approx(-0.35, rel=1e-6)
    assert wire.command.throttle_pct == pytest.approx(42.5, rel=1e-6)


def test_state_round_trip():
    s = SimState(
        time_us=10_000,
        airspeed_m_s=40.12,
        alpha_rad=0.1257,
        theta_rad=0.2,
        q_rad_s=-0.03,
        alt_m=4999.123,
        heading_rad=math.radians(30),
        lat_deg=47.3977,
        lon_deg=8.5456,
        vel_ned_m_s=(34.0, 19.6, -1.5),
        accel_body_m_s2=(0.5, 0.0, -9.7),
        ind_airspeed_m_s=31.0,
        actuators=ActuatorCommand(-0.28, 42.6, 0.3),
    )
    msgs = parse(b"".join(encode_state(simlink.new_mavlink(1, 25), s)))
    assert [m.get_type() for m in msgs] == ["AOA_SSA", "ACTUATOR_OUTPUT_STATUS", "HIL_STATE_QUATERNION"]
    byname = {m.get_type(): m for m in msgs}
    back = decode_state(byname["HIL_STATE_QUATERNION"], byname["AOA_SSA"], byname["ACTUATOR_OUTPUT_STATUS"])
    assert back.time_us == s.time_us
    assert back.airspeed_m_s == pytest.approx(s.airspeed_m_s, abs=0.005)  # cm/s on the wire
    assert back.alt_m == pytest.approx(s.alt_m, abs=0.0005)  # mm
    assert back.alpha_rad == pytest.approx(s.alpha_rad, rel=1e-6)  # float deg
    assert back.theta_rad == pytest.approx(s.theta_rad, abs=1e-6)
    assert back.heading_rad == pytest.approx(s.heading_rad, abs=1e-6)
    assert back.q_rad_s == pytest.approx(s.q_rad_s, rel=1e-6)
    assert back.lat_deg == pytest.approx(s.lat_deg, abs=1e-7)
    assert back.vel_ned_m_s == pytest.approx(s.vel_ned_m_s, abs=0.005)
    assert back.accel_body_m_s2 == pytest.approx(s.accel_body_m_s2, abs=0.01)
    assert back.actuators.throttle_pct == pytest.approx(42.6, rel=1e-6)


@pytest.mark.parametrize("theta, psi", [(0.0, 0.0), (0.3, 1.0), (-0.4, -2.5), (1.2, 3.0)])
def test_quaternion_pitch_heading_round_trip(theta, psi):
    q = simlink.pitch_heading_quaternion(theta, psi)
    assert sum(v * v for v in q) == pytest.approx(1.0)
    assert simlink.quaternion_pitch_heading(*q) == pytest.approx((theta, psi))


def test_out_of_range_wire_values_are_clamped_not_crashing():
    s = SimState(
        0,
        1e6,
        0.0,
        0.0,
        0.0,
        1e12,
        0.0,
        95.0,
        500.0,
        (1e9, 0.0, -1e9),
        (math.nan, 0.0, 0.0),
        1e6,
        ActuatorCommand(0.0, 0.0, 0.0),
    )
    msgs = parse(b"".join(encode_state(simlink.new_mavlink(1, 25), s)))
    assert msgs[-1].true_airspeed == 65535 and msgs[-1].xacc == 0


def test_endpoint_parsing():
    from morph_core.errors import SimLinkError
    from sitl_plant.server import parse_udpin

    assert parse_udpin("udpin:127.0.0.1:14560") == ("127.0.0.1", 14560)
    for bad in ("udpout:127.0.0.1:1", "udpin:127.0.0.1", "tcp:1:2", "udpin:h:99999"):
        with pytest.raises(SimLinkError):
            parse_udpin(bad)
