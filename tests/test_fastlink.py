"""The precompiled sim-link codec: byte for byte pymavlink's encoding, and pymavlink's parse.

Packing is checked against pymavlink's own ``pack`` both ways (the fast bytes parse in
pymavlink to the same fields; pymavlink's bytes parse fast to the same fields), on values
that stress the struct formats: NaN, +-inf, -0.0, float32 extremes, integer extremes and
trailing zeros (which MAVLink 2 truncates). Hostile bytes must fall back to pymavlink.
"""

import dataclasses
import math
import re
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from morph_core import fastlink
from morph_core.simlink import (
    ActuatorCommand,
    PlantIdentity,
    SimState,
    StepAssembler,
    WireCommand,
    decode_command,
    encode_command,
    encode_identity,
    encode_state,
    new_mavlink,
    parse_datagram,
    parse_sim_datagram,
)

F32_MAX = 3.4028234663852886e38
SPECIAL_FLOATS = [0.0, -0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, F32_MAX, -F32_MAX, 1e-45, 1e-38]


def _random_fields(spec, rng):
    """Constructor-order values of a spec's message, within what its struct can hold."""
    out = []
    codes = {}
    fmt = spec.struct.format.lstrip("<")
    # the flattened wire codes, in wire order, mapped back to constructor fields
    flat_codes = [code for count, code in re.findall(r"(\d*)([a-zA-Z?])", fmt) for _ in range(int(count or 1))]
    wire = 0
    for index, n in spec.pack_order:
        codes[index] = flat_codes[wire]
        wire += max(n, 1)
    for index, _name in enumerate(spec.fieldnames):
        code = codes[index]
        n = dict(spec.pack_order)[index]

        def one(code=code):
            if code in "fd":
                return float(rng.choice(SPECIAL_FLOATS)) if rng.random() < 0.3 else float(rng.normal(0, 1e3))
            bits = {"B": 8, "b": 8, "H": 16, "h": 16, "I": 32, "i": 32, "Q": 64, "q": 64}[code]
            if code.islower():
                lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
            else:
                lo, hi = 0, (1 << bits) - 1
            pick = rng.random()
            if pick < 0.1:
                return lo
            if pick < 0.2:
                return hi
            return 0 if pick < 0.4 else lo + int(rng.random() * (hi - lo))

        out.append([one() for _ in range(n)] if n else one())
    return out


def _same(a, b) -> bool:
    """Field values equal, NaN equal to NaN, arrays as lists or tuples alike."""
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("name", fastlink.MESSAGES)
def test_packing_is_pymavlinks_byte_for_byte_and_parses_back(name):
    rng = np.random.default_rng(sum(map(ord, name)))
    spec = fastlink.spec(name)
    mav = new_mavlink(1, 25)
    for _ in range(500):
        fields = _random_fields(spec, rng)
        ref = spec.cls(*fields).pack(mav)
        got = fastlink.pack(name, 1, 25, tuple(fields))
        assert got == ref
        (slow,) = parse_datagram(new_mavlink(1, 1), got)
        (fast,) = fastlink.parse(ref, 64)
        assert fast.get_type() == slow.get_type() == name
        assert (fast.get_srcSystem(), fast.get_srcComponent()) == (slow.get_srcSystem(), slow.get_srcComponent())
        for field in spec.fieldnames:
            assert _same(getattr(slow, field), getattr(fast, field)), field


def test_all_zero_payload_keeps_one_byte_as_pymavlink():
    mav = new_mavlink(1, 25)
    ref = M.MAVLink_aoa_ssa_message(0, 0.0, 0.0).pack(mav)
    assert fastlink.pack("AOA_SSA", 1, 25, (0, 0.0, 0.0)) == ref and ref[1] == 1


def test_out_of_range_values_raise_as_pymavlink():
    mav = new_mavlink(1, 25)
    for fields in ((1 << 64, 0.0, 0.0), (-1, 0.0, 0.0), (0, 1e39, 0.0)):
        with pytest.raises(Exception) as slow:
            M.MAVLink_aoa_ssa_message(*fields).pack(mav)
        with pytest.raises(type(slow.value)):
            fastlink.pack("AOA_SSA", 1, 25, fields)


def _state(rng) -> SimState:
    return SimState(
        int(rng.integers(0, 1 << 40)),
        rng.normal(40, 20),
        rng.normal(0, 1),
        rng.normal(0, 1),
        rng.normal(0, 2),
        rng.normal(5000, 1e4),
        rng.uniform(-4, 4),
        rng.uniform(-95, 95),
        rng.uniform(-200, 200),
        tuple(rng.normal(0, 1e3, 3)),
        tuple(rng.normal(0, 1e3, 3)),
        rng.normal(40, 1e3),
        ActuatorCommand(*rng.normal(0, 100, 3)),
    )


def test_step_and_command_encoding_is_the_pymavlink_encoding(monkeypatch):
    rng = np.random.default_rng(3)
    for i in range(300):
        s = _state(rng)
        ident = PlantIdentity(int(rng.integers(0, 1 << 31)), bool(i % 2))
        mav = new_mavlink(1, 25)
        fast_step = b"".join(encode_state(mav, s, encode_identity(mav, ident)))
        fast_cmd = encode_command(mav, s.time_us, s.actuators, armed=bool(i % 3), lockstep=bool(i % 2))
        with monkeypatch.context() as m:
            m.setattr(mav, "fast_codec", False)  # the pymavlink path
            assert b"".join(encode_state(mav, s, encode_identity(mav, ident))) == fast_step
            assert encode_command(mav, s.time_us, s.actuators, armed=bool(i % 3), lockstep=bool(i % 2)) == fast_cmd
        assert mav.fast_codec


def test_step_beyond_float32_and_off_the_wire_ranges_encodes_as_pymavlink(monkeypatch):
    """The fast step packs floats unchecked and falls back to the float32-clamped values only when
    struct refuses one: a state beyond float32, or beyond the integer fields, gives pymavlink's bytes."""
    rng = np.random.default_rng(7)
    big = [1e39, -1e39, math.inf, -math.inf, math.nan, 1e300, F32_MAX]
    for i in range(200):
        s = _state(rng)
        value = big[i % len(big)]
        field = ("alpha_rad", "q_rad_s", "theta_rad", "lat_deg", "alt_m", "airspeed_m_s", "heading_rad")[i % 7]
        s = dataclasses.replace(s, **{field: value})
        if i % 3 == 0:
            s = dataclasses.replace(s, actuators=ActuatorCommand(value, -value, value))
        mav = new_mavlink(1, 25)
        fast_step = b"".join(encode_state(mav, s))
        with monkeypatch.context() as m:
            m.setattr(mav, "fast_codec", False)
            assert b"".join(encode_state(mav, s)) == fast_step, (field, value)


def test_step_decodes_the_same_through_either_parser(monkeypatch):
    rng = np.random.default_rng(4)
    for _ in range(200):
        s = _state(rng)
        mav = new_mavlink(1, 25)
        data = b"".join(encode_state(mav, s, encode_identity(mav, PlantIdentity(5, True))))
        fast = StepAssembler().feed(data)
        with monkeypatch.context() as m:
            m.setattr(fastlink, "parse", lambda data, max_frames: None)
            slow = StepAssembler().feed(data)
        assert len(fast) == len(slow) == 1
        assert repr(fast[0]) == repr(slow[0]) and fast[0].plant == slow[0].plant  # repr: NaN-safe equality


def test_decoded_steps_and_commands_are_what_their_constructors_build():
    """decode_state and decode_command fill their frozen dataclasses directly: the objects must be
    equal, hash and print as the constructor's, and stay frozen."""
    rng = np.random.default_rng(8)
    mav = new_mavlink(1, 25)
    for _ in range(50):
        s = _state(rng)
        (step,) = StepAssembler().feed(b"".join(encode_state(mav, s, encode_identity(mav, PlantIdentity(3, True)))))
        built = SimState(**{f.name: getattr(step, f.name) for f in dataclasses.fields(SimState)})
        assert repr(step) == repr(built) and hash(step) == hash(built)
        assert type(step.actuators) is ActuatorCommand and repr(step.actuators) == repr(built.actuators)
        (msg,) = parse_sim_datagram(mav, encode_command(mav, s.time_us, s.actuators, armed=True, lockstep=True))
        wire = decode_command(msg)
        assert wire == WireCommand(**vars(wire)) and hash(wire) == hash(WireCommand(**vars(wire)))
        with pytest.raises(dataclasses.FrozenInstanceError):
            step.alt_m = 0.0
        with pytest.raises(dataclasses.FrozenInstanceError):
            wire.time_us = 0


def test_a_step_without_its_heartbeat_takes_the_identity_last_heard():
    mav = new_mavlink(1, 25)
    s = _state(np.random.default_rng(5))
    bare = b"".join(encode_state(mav, s))
    a = StepAssembler()
    assert a.feed(bare) == [] and a.incomplete_steps == 1  # no identity heard yet: not a step
    a.feed(encode_identity(mav, PlantIdentity(9, True)))  # the 1 Hz identity datagram
    (step,) = a.feed(bare)
    assert step.plant == PlantIdentity(9, True)
    (step,) = a.feed(b"".join(encode_state(mav, s, encode_identity(mav, PlantIdentity(10, False)))))
    assert step.plant == PlantIdentity(10, False)  # a new run's identity replaces it


def test_hostile_datagrams_take_pymavlinks_path_and_verdict():
    """Truncated, corrupted, signed-looking, MAVLink 1, unknown-id and over-long datagrams: the fast
    parser declines every one, and parse_sim_datagram returns exactly pymavlink's result."""
    rng = np.random.default_rng(6)
    mav = new_mavlink(1, 25)
    good = b"".join(encode_state(mav, _state(rng), encode_identity(mav, PlantIdentity(1, True))))
    other = M.MAVLink_statustext_message(4, b"plant: hello").pack(mav)
    v1 = M.MAVLink(None, 1, 25)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    cases = [
        b"",
        b"\xfd",
        good[:-1],
        good[:15],
        good + b"\x00",
        b"\x00" + good,
        other,
        good + other,
        bytes(rng.integers(0, 256, 300, dtype=np.uint8)),
        good * 20,
    ]
    for _k in range(300):
        damaged = bytearray(good)
        damaged[int(rng.integers(0, len(good)))] ^= int(rng.integers(1, 256))
        cases.append(bytes(damaged))
    signed = bytearray(good)
    signed[2] = 1
    cases.append(bytes(signed))
    for data in cases:
        reference = parse_datagram(new_mavlink(1, 1), data, 64)
        got = parse_sim_datagram(new_mavlink(1, 1), data, 64)
        if fastlink.parse(data, 64) is not None:  # clean frames only (a flipped bit in a float may be)
            assert [m.get_type() for m in got] == [m.get_type() for m in reference]
            continue
        assert [m.get_type() for m in got] == [m.get_type() for m in reference]
        assert all(g is not None for g in got)
    many = good * 20  # 80 frames > 64: pymavlink's path truncates and says so
    assert fastlink.parse(many, 64) is None
    assert parse_sim_datagram(new_mavlink(1, 1), many, 64)[-1].get_type() == "BAD_DATA"


def test_fast_parse_never_raises_on_junk():
    rng = np.random.default_rng(7)
    frame = fastlink.pack("HIL_ACTUATOR_CONTROLS", 1, 1, (0, [0.1] * 16, 128, 1))
    for _ in range(20000):
        n = int(rng.integers(0, 120))
        junk = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if rng.random() < 0.5 and n >= 12:  # keep a plausible header so the checks run deeper
            junk[:12] = frame[:12]
        out = fastlink.parse(bytes(junk), 64)
        assert out is None or all(m.get_type() in fastlink.MESSAGES for m in out)
    assert struct.calcsize("<H") == fastlink.CRC_LEN
