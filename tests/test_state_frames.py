"""The plant's compiled state frames: byte for byte the sim link's encoder on the plant's sample.

:func:`morph_core.kernels.state_frames.pack_state` is compared with ``encode_state`` (the precompiled codec
and pymavlink's) on random SimStates and on the values that stress the wire: NaN, infinities, values
beyond float32 (``struct`` refuses them and the encoder packs +-inf), integers beyond their fields (clamped),
halves (rounded to even). ``Plant.state_datagram`` is compared with ``encode_state(plant.sample())`` along
flights: still air and a wind, with and without noise, the first step (elevator and throttle not yet set).
"""

import math

import numpy as np
import pytest

from morph_core import kernels
from morph_core.simlink import ActuatorCommand, PlantIdentity, SimState, encode_identity, encode_state, new_mavlink

pytest.importorskip("numba")
from morph_core.kernels import state_frames as kf  # noqa: E402

HOSTILE = [math.nan, -math.nan, math.inf, -math.inf, 1e39, -1e39, 3.4028235677973366e38, 1e300, -1e300]
EDGES = [0.0, -0.0, 0.5, 1.5, 2.5, -2.5, 5e-324, 1e-40, 3.4028234663852886e38, 21474836.475, 32767.5, 327.675]


def _pack(mav, s: SimState, work) -> bytes:
    a = s.actuators
    n = kf.pack_state(
        *(work[k] for k in ("out", "pay", "values", "slots", "heads", "bounds")),
        mav.seq, mav.srcSystem, mav.srcComponent, s.time_us,
        s.airspeed_m_s, s.alpha_rad, s.theta_rad, s.q_rad_s, s.alt_m, s.heading_rad, s.lat_deg, s.lon_deg,
        *s.vel_ned_m_s, *s.accel_body_m_s2, s.ind_airspeed_m_s, a.elevator_rad, a.throttle_pct, a.xi,
    )  # fmt: skip
    return work["out"][:n].tobytes()


def _state(rng, values) -> SimState:
    v = values
    return SimState(
        time_us=int(rng.integers(0, 2**63)),
        airspeed_m_s=v[0],
        alpha_rad=v[1],
        theta_rad=v[2],
        q_rad_s=v[3],
        alt_m=v[4],
        heading_rad=v[5],
        lat_deg=v[6],
        lon_deg=v[7],
        vel_ned_m_s=(v[8], v[9], v[10]),
        accel_body_m_s2=(v[11], v[12], v[13]),
        ind_airspeed_m_s=v[14],
        actuators=ActuatorCommand(v[15], v[16], v[17]),
    )


@pytest.mark.parametrize("fast", [True, False], ids=["precompiled codec", "pymavlink"])
def test_the_kernel_packs_what_the_encoder_packs_on_random_and_hostile_states(fast):
    mav = new_mavlink(1, 1)
    mav.fast_codec = fast and mav.fast_codec
    work = kf.new_work()
    rng = np.random.default_rng(7)
    special = HOSTILE + EDGES
    for i in range(3000 if fast else 600):
        values = rng.normal(size=18) * rng.choice([1e-3, 1.0, 100.0, 1e4, 1e8, 1e12], size=18)
        if i % 2:
            for j in rng.integers(0, 18, size=int(rng.integers(1, 6))):
                values[j] = special[int(rng.integers(len(special)))]
        s = _state(rng, values.tolist())
        assert _pack(mav, s, work) == b"".join(encode_state(mav, s)), (i, values)


def test_each_integer_field_is_rounded_half_to_even_and_clamped_as_the_encoder_does():
    mav, work, rng = new_mavlink(1, 1), kf.new_work(), np.random.default_rng(3)
    base = [40.0, 0.1, 0.2, 0.0, 5000.0, 0.3, 45.0, 7.0, 1.0, 2.0, 3.0, 0.5, 0.0, -9.0, 38.0, -0.2, 40.0, 0.2]
    for slot in (0, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14):  # every value that ends in an integer field
        for value in HOSTILE + EDGES + [x / 100.0 for x in (-327685.0, 327665.0, 3276750.0)] + [90.00000005, 9e9]:
            v = list(base)
            v[slot] = value
            s = _state(rng, v)
            assert _pack(mav, s, work) == b"".join(encode_state(mav, s)), (slot, value)


def test_an_all_zero_payload_keeps_one_byte():
    mav, work = new_mavlink(1, 1), kf.new_work()
    s = SimState(
        0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, ActuatorCommand(0.0, 0.0, 0.0)
    )
    frames = _pack(mav, s, work)
    assert frames == b"".join(encode_state(mav, s))
    assert frames[1] == 1  # AOA_SSA: nothing but zeros, one byte of payload on the wire


def test_the_layouts_are_pymavlinks():
    from morph_core import fastlink

    slots, heads = kf.layouts()
    for m, name in enumerate(kf.MESSAGES):
        spec = fastlink.spec(name)
        assert tuple(heads[m, :3]) == (spec.id, spec.crc_extra, spec.size)
        n = heads[m, 3]
        assert slots[m, n - 1, 1] < spec.size and slots[m, 0].tolist() == [0, 0]  # the u64 time first


def _plant(wind: str | None, noise: bool, seed: int = 4):
    from morph_core.airframe import load_airframe
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings
    from sitl_plant.wind import load_wind

    settings = load_settings(data_path("noise_paper.toml") if noise else None).with_changes(seed=seed)
    with kernels.forced(True):
        return Plant(load_airframe(data_path(DEFAULT_AIRFRAME)), settings, wind=load_wind(wind) if wind else None)


@pytest.mark.parametrize("wind,noise", [(None, False), (None, True), ("severe", True), ("moderate", False)], ids=str)
def test_the_plants_datagram_is_the_encoder_on_its_sample_along_a_flight(wind, noise):
    plant = _plant(wind, noise)
    assert plant._compiled is not None
    mav = new_mavlink(1, 1)
    identity = encode_identity(mav, PlantIdentity(run_id=77, lockstep=True))
    rng = np.random.default_rng(11)
    for k in range(800):
        head = identity if k % 7 == 0 else b""
        assert plant.state_datagram(mav, head) == b"".join(encode_state(mav, plant.sample(), head)), k
        plant.set_demand(ActuatorCommand(-0.29 + 0.05 * rng.standard_normal(), 42 + 20 * rng.standard_normal(), 0.2))
        plant.step()


def test_the_numpy_plant_and_a_signing_codec_take_the_encoder():
    from morph_core.airframe import load_airframe
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings

    with kernels.forced(False):
        plain = Plant(load_airframe(data_path(DEFAULT_AIRFRAME)), load_settings(None))
    assert plain._compiled is None
    compiled = _plant(None, False)
    mav = new_mavlink(1, 1)
    assert plain.state_datagram(mav) == compiled.state_datagram(mav) == b"".join(encode_state(mav, plain.sample()))
    signing = new_mavlink(1, 1)
    signing.signing.secret_key = bytes(32)
    signing.signing.sign_outgoing = True
    signed = compiled.state_datagram(signing)  # signed frames (a timestamp in each: no two alike)
    assert (
        signed[0] == 0xFD
        and signed[2] == 0x01
        and len(signed) == len(b"".join(encode_state(signing, compiled.sample())))
    )


# --------------------------------------------------------------------------- the autopilot's decoder


def _fields(steps) -> list[str]:
    """Every field of every step, NaN-aware and bit-exact (repr of the floats' hex)."""

    def one(v):
        if isinstance(v, float):
            return v.hex()
        if isinstance(v, tuple):
            return tuple(one(x) for x in v)
        if isinstance(v, ActuatorCommand):
            return tuple(one(x) for x in (v.elevator_rad, v.throttle_pct, v.xi))
        return repr(v)

    return [repr(sorted((k, one(v)) for k, v in vars(s).items())) for s in steps]


def _counts(a) -> tuple:
    return (a.bad_frames, a.foreign_frames, a.incomplete_steps, list(a.statustexts), a.identity)


def _mutations(rng, good: bytes, identity: bytes, plant_mav):
    """The datagram as sent, and what a hostile or broken link makes of it."""
    yield good
    flip = bytearray(good)
    flip[int(rng.integers(len(good)))] ^= 1 << int(rng.integers(8))
    yield bytes(flip)
    yield good[: int(rng.integers(1, len(good)))]
    yield good + bytes([int(rng.integers(256))])
    yield identity + good
    yield good + identity
    frames = _split(good)
    yield b"".join(frames[::-1])
    yield frames[0] + frames[0] + frames[2]
    yield frames[0] + frames[1]
    yield frames[0] + frames[1] + frames[2] + frames[2]
    foreign = new_mavlink(9, 1)
    yield b"".join(encode_state(foreign, _state(rng, [0.5] * 18)))
    yield bytes(rng.integers(0, 256, size=int(rng.integers(1, 200)), dtype=np.uint8))
    statustext = plant_mav.statustext_encode(4, b"plant: hello").pack(plant_mav)
    yield statustext + good


def _split(datagram: bytes) -> list[bytes]:
    out, at = [], 0
    while at < len(datagram):
        n = datagram[at + 1]
        out.append(datagram[at : at + 10 + n + 2])
        at += 10 + n + 2
    return out


def test_the_decoder_gives_the_parsers_steps_and_counts_on_good_hostile_and_broken_datagrams():
    from morph_core.simlink import PLANT_COMPONENT_ID, PLANT_SYSTEM_ID, StepAssembler

    fast, slow = StepAssembler(), StepAssembler()
    slow._decoder = None
    assert fast._decoder is not None
    plant_mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
    identity = encode_identity(plant_mav, PlantIdentity(run_id=1234, lockstep=True))
    rng = np.random.default_rng(5)
    before_identity = b"".join(encode_state(plant_mav, _state(rng, [1.0] * 18)))
    assert fast.feed(before_identity) == slow.feed(before_identity) == []  # no identity yet: incomplete
    for a in (fast, slow):
        a.feed(identity)
    special = HOSTILE + EDGES
    decoded = 0
    for i in range(1500):
        values = rng.normal(size=18) * rng.choice([1e-3, 1.0, 100.0, 1e4, 1e8], size=18)
        if i % 2:
            for j in rng.integers(0, 18, size=int(rng.integers(1, 5))):
                values[j] = special[int(rng.integers(len(special)))]
        s = _state(rng, values.tolist())
        if i % 5 == 0:
            s = SimState(**{**vars(s), "time_us": (0, 2**53 - 1, 2**53, 2**64 - 1)[int(rng.integers(4))]})
        good = b"".join(encode_state(plant_mav, s))
        for data in _mutations(rng, good, identity, plant_mav):
            got, want = fast.feed(data), slow.feed(data)
            assert _fields(got) == _fields(want), (i, data.hex())
            assert _counts(fast) == _counts(slow), i
            decoded += bool(got)
    assert decoded > 1500  # most good datagrams went through the kernel, and matched


def test_the_decoder_reads_the_plants_own_frames_along_a_flight():
    from morph_core.simlink import PLANT_COMPONENT_ID, PLANT_SYSTEM_ID, StepAssembler, decode_state

    plant = _plant("moderate", True)
    mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
    identity = PlantIdentity(run_id=5, lockstep=True)
    fast = StepAssembler()
    fast.feed(encode_identity(mav, identity))
    for _ in range(300):
        data = plant.state_datagram(mav)
        (step,) = fast.feed(data)
        m = {msg.get_type(): msg for msg in _parsed(data)}
        want = decode_state(m["HIL_STATE_QUATERNION"], m["AOA_SSA"], m["ACTUATOR_OUTPUT_STATUS"], fast.identity)
        assert _fields([step]) == _fields([want])
        plant.set_demand(ActuatorCommand(-0.29, 42.0, 0.3))
        plant.step()


def _parsed(data):
    from morph_core.simlink import parse_datagram

    return parse_datagram(new_mavlink(1, 1), data)


# --------------------------------------------------------------------------- the plant that builds what is read


def _readings(plant):
    w = plant.wind_sample
    return (
        plant.time_us,
        plant.state,
        plant.inertial_state,
        plant.track_m,
        plant.actuators,
        plant.applied,
        plant._sensor_noise,
        plant.sensed_state(),
        None if w is None else (w.x_m_s, w.z_m_s, w.gust_u_m_s, w.gust_w_m_s),
    )


@pytest.mark.parametrize("wind,noise", [(None, True), ("moderate", True), (None, False)], ids=str)
def test_a_plant_read_only_now_and_then_flies_as_one_read_every_step(wind, noise):
    """The compiled plant builds its attributes when read: leaving them unread for many steps changes nothing,
    and its truth record is what the attributes say, on both paths."""
    from morph_core.airframe import load_airframe
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings
    from sitl_plant.wind import load_wind

    settings = load_settings(data_path("noise_paper.toml") if noise else None).with_changes(seed=9)

    def plant(compiled):
        with kernels.forced(compiled):
            return Plant(load_airframe(data_path(DEFAULT_AIRFRAME)), settings, wind=load_wind(wind) if wind else None)

    every, seldom, numpy = plant(True), plant(True), plant(False)
    assert every._compiled is not None and numpy._compiled is None
    rng = np.random.default_rng(2)
    for k in range(600):
        cmd = ActuatorCommand(
            -0.29 + 0.05 * rng.standard_normal(), 42 + 20 * rng.standard_normal(), 0.2 + 0.2 * k / 600
        )
        for p in (every, seldom, numpy):
            p.set_demand(cmd)
            p.step()
        read = _readings(every)
        assert every.truth() == (read[0], read[1], read[3], read[5], every.demand, every.wind_sample)
        if k % 97 == 0:
            assert _readings(seldom) == read
    assert _readings(seldom) == _readings(every)
    if wind is None:  # still air: the compiled path is the numpy one bit for bit (in a wind: to rounding)
        assert _readings(numpy) == _readings(every)
        assert numpy.truth() == every.truth()


def test_a_value_set_from_outside_is_where_the_next_step_starts():
    a, b = _plant(None, True), _plant(None, True)
    for p in (a, b):
        p.set_demand(ActuatorCommand(-0.3, 45.0, 0.4))
        p.step()
    state = (39.0, 0.13, 0.12, 0.01, 4990.0)
    a.state, a.track_m, a.actuators = state, 12.5, ActuatorCommand(-0.31, 44.0, 0.35)
    assert (a.state, a.track_m, a.actuators) == (state, 12.5, ActuatorCommand(-0.31, 44.0, 0.35))
    a.step()
    b.state, b.track_m, b.actuators = state, 12.5, ActuatorCommand(-0.31, 44.0, 0.35)
    _ = b.applied, b._sensor_noise  # read before the step: the same flight
    b.step()
    assert _readings(a) == _readings(b)
    assert a.state != state and a.track_m > 12.5
