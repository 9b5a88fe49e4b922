"""The sim-link wire contract between the plant and the autopilot.

This module is the single place where sim-link MAVLink fields are converted
to and from SI units, and where the actuator index map is written down.

Autopilot -> plant: ``HIL_ACTUATOR_CONTROLS``
    controls[ELEVATOR] in [-1, 1]  -> elevator = value * 0.7 rad
    controls[THROTTLE] in [0, 1]   -> throttle = value * 100 %
    controls[SPAN]     in [0, 1]   -> the span ratio ξ, xi (the span command)
    flags bit 0 (HIL_LOCKSTEP_FLAG) marks lockstep; ``mode`` carries
    MAV_MODE_FLAG_SAFETY_ARMED when armed.

    ``time_usec`` is the plant time of the state the command answers: in
    lockstep the plant steps only for a command that answers its current state,
    and answers any other (a duplicate, a re-send, one from before a plant
    restart) with its current state and no step. So a command or a step lost on
    the way can be re-sent at once, and a duplicate never double-steps.

Plant -> autopilot, after every physics step, in one UDP datagram, in this order:
    ``HEARTBEAT`` (the plant's identity: ``custom_mode`` holds a random run id in
    bits 0-30 and the lockstep flag in bit 31) on the steps that carry it,
    ``AOA_SSA`` (alpha), ``ACTUATOR_OUTPUT_STATUS`` (actual actuator positions,
    same index map and scaling as the command), then ``HIL_STATE_QUATERNION``,
    which closes the step: a client that has it has the whole step. Within one
    run a step's time only grows; a new run id is a restarted plant.
    The identity rides on every step until the peer has answered one of this
    run (so no step of a new run can be taken for the old run's), then on
    every IDENTITY_EVERY_STEPS-th step, and on every state sent for a HEARTBEAT
    or re-sent for a command that did not step; a step without it belongs to the
    identity last heard (:class:`StepAssembler`).
Plus the identity ``HEARTBEAT`` at 1 Hz (wall clock) and ``STATUSTEXT`` for faults.
All of it from system PLANT_SYSTEM_ID, component PLANT_COMPONENT_ID.
Both ends pack and parse these frames with :mod:`morph_core.fastlink` (byte for byte
pymavlink's encoding; pymavlink parses whatever is not a clean sim-link datagram).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from . import fastlink, kernels
from .geo import along_track_offset_m, offset_latlon_deg
from .renamed import NOT_GIVEN, renamed_attribute, renamed_keyword
from .wire_units import (
    DEG_E7,
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    LAT_E7_LIMIT,
    LON_E7_LIMIT,
    UINT16_MAX,
    clamp_ints,
    cm_s_to_m_s,
    e7_to_deg,
    mm_to_m,
)

# --- actuator index map (HIL_ACTUATOR_CONTROLS.controls, ACTUATOR_OUTPUT_STATUS.actuator)
ACTUATOR_CHANNELS = ("elevator", "throttle", "span")
ELEVATOR, THROTTLE, SPAN = (ACTUATOR_CHANNELS.index(n) for n in ("elevator", "throttle", "span"))
N_CONTROLS = 16  # length of HIL_ACTUATOR_CONTROLS.controls
ELEVATOR_FULL_SCALE_RAD = 0.7  # controls[ELEVATOR] = +-1 <-> +-0.7 rad
THROTTLE_FULL_SCALE_PCT = 100.0  # controls[THROTTLE] = 1 <-> 100 %
HIL_LOCKSTEP_FLAG = 1  # HIL_ACTUATOR_CONTROLS.flags bit 0
ACTIVE_MASK = (1 << len(ACTUATOR_CHANNELS)) - 1

PLANT_SYSTEM_ID = 1
PLANT_COMPONENT_ID = mavlink.MAV_COMP_ID_USER1  # MAVLink reserves no id for simulators
STEP_CLOSING_MESSAGE = "HIL_STATE_QUATERNION"
IDENTITY_EVERY_STEPS = 100  # a step carries the identity HEARTBEAT at least this often (1 s at 10 ms)

RUN_ID_BITS = 31  # HEARTBEAT.custom_mode bits 0-30: the plant's run id
LOCKSTEP_BIT = 1 << RUN_ID_BITS  # HEARTBEAT.custom_mode bit 31: the plant runs in lockstep
# A frame never spans datagrams and a step is four frames: more than this many
# frames in one datagram is not a peer speaking MAVLink over UDP, so the rest is
# dropped unparsed (parsing 5000 packed frames would take ~100 ms of the loop).
MAX_FRAMES_PER_DATAGRAM = 64

STANDARD_GRAVITY_M_S2 = 9.80665  # m/s^2 per g, for the milli-g acceleration fields
_RHO_SEA_LEVEL = 1.225  # kg/m^3, for indicated airspeed


def new_mavlink(system_id: int, component_id: int) -> mavlink.MAVLink:
    """A MAVLink 2 (ardupilotmega) codec that reports bad bytes instead of raising.

    ``fast_codec``: the sim-link functions below may pack and parse its frames with
    :mod:`morph_core.fastlink` (the same bytes); off with ``MORPH_COMPILED=0``, the switch of
    the whole fast path (:mod:`morph_core.kernels`), so the old path can be measured beside it."""
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    mav.fast_codec = kernels.requested() and fastlink.available()
    return mav


def _reset_parser(mav: mavlink.MAVLink) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


def parse_datagram(mav: mavlink.MAVLink, data: bytes, max_frames: int = MAX_FRAMES_PER_DATAGRAM) -> list:
    """The messages of one UDP datagram, parsed from a clean parser state.

    A frame never spans datagrams, so a truncated or garbage datagram must not
    leave half a frame that would swallow the next, valid one. At most
    ``max_frames`` messages are parsed; if more remain, the rest of the datagram
    is dropped and a BAD_DATA entry says so. pymavlink raises on some malformed
    input even when robust: that datagram yields one BAD_DATA entry.
    """
    _reset_parser(mav)
    out = []
    try:
        m = mav.parse_char(data)
        while m is not None:
            out.append(m)
            if len(out) >= max_frames:
                if mav.buf_len() > 0:
                    out.append(mavlink.MAVLink_bad_data(bytearray(), f"more than {max_frames} frames in one datagram"))
                break
            m = mav.parse_char(b"")
    except Exception:
        out.append(mavlink.MAVLink_bad_data(bytearray(data[:32]), "unparsable datagram"))
    _reset_parser(mav)
    return out


def fast_codec(mav: mavlink.MAVLink) -> bool:
    """The precompiled codec (:mod:`morph_core.fastlink`) may stand in for ``mav``: made by
    :func:`new_mavlink` with the fast path on, and neither signing nor checking signatures (the
    sim link never does). Any other codec object goes through pymavlink."""
    return getattr(mav, "fast_codec", False) and not mav.signing.sign_outgoing and mav.signing.secret_key is None


def parse_sim_datagram(mav: mavlink.MAVLink, data: bytes, max_frames: int = MAX_FRAMES_PER_DATAGRAM) -> list:
    """:func:`parse_datagram` for the sim link: a datagram of clean sim-link frames goes through the
    precompiled parser (the same messages, as :class:`fastlink.FastMessage` tuples), anything else
    through pymavlink, so hostile bytes are judged, counted and reported as before."""
    if fast_codec(mav):
        out = fastlink.parse(data, max_frames)
        if out is not None:
            return out
    return parse_datagram(mav, data, max_frames)


_set_field = object.__setattr__


@dataclass(frozen=True)
class ActuatorCommand:
    """Actuator demand in SI units: elevator (rad), throttle (%) and the span ratio ξ, ``xi`` (0..1 of the
    span's travel).

    ``span_ratio``, the former name of ``xi``, still works for one release as a keyword and as an attribute,
    with a DeprecationWarning (:mod:`morph_core.renamed`). Equality, hashing and ``repr`` are the
    dataclass's, over ``(elevator_rad, throttle_pct, xi)``."""

    elevator_rad: float
    throttle_pct: float
    xi: float

    def __init__(
        self, elevator_rad: float, throttle_pct: float, xi: float = NOT_GIVEN, *, span_ratio: float = NOT_GIVEN
    ) -> None:
        if span_ratio is not NOT_GIVEN:
            xi = renamed_keyword("ActuatorCommand", "span_ratio", "xi", xi, span_ratio)
        elif xi is NOT_GIVEN:
            raise TypeError("ActuatorCommand() missing 1 required argument: 'xi'")
        # as the dataclass's own __init__ sets a frozen instance's fields (instances so made read their
        # fields faster than ones filled through __dict__)
        _set_field(self, "elevator_rad", elevator_rad)
        _set_field(self, "throttle_pct", throttle_pct)
        _set_field(self, "xi", xi)

    span_ratio = renamed_attribute("ActuatorCommand", "span_ratio", "xi")


_new_object = object.__new__


def actuator_command(elevator_rad: float, throttle_pct: float, xi: float) -> ActuatorCommand:
    """``ActuatorCommand(elevator_rad, throttle_pct, xi)``, equal in every way, for code that makes one
    per physics step: it fills the instance directly instead of through ``__init__``'s three
    ``object.__setattr__`` calls (about 2.2x faster)."""
    cmd = _new_object(ActuatorCommand)
    d = cmd.__dict__
    d["elevator_rad"] = elevator_rad
    d["throttle_pct"] = throttle_pct
    d["xi"] = xi
    return cmd


@dataclass(frozen=True)
class WireCommand:
    """A decoded HIL_ACTUATOR_CONTROLS, not yet checked: values may be NaN or out of range."""

    time_us: int
    command: ActuatorCommand
    armed: bool
    lockstep: bool


def encode_command(mav: mavlink.MAVLink, time_us: int, cmd: ActuatorCommand, *, armed: bool, lockstep: bool) -> bytes:
    """Pack a command as HIL_ACTUATOR_CONTROLS."""
    controls = [0.0] * N_CONTROLS
    controls[ELEVATOR] = cmd.elevator_rad / ELEVATOR_FULL_SCALE_RAD
    controls[THROTTLE] = cmd.throttle_pct / THROTTLE_FULL_SCALE_PCT
    controls[SPAN] = cmd.xi
    mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    flags = HIL_LOCKSTEP_FLAG if lockstep else 0
    if fast_codec(mav):
        return fastlink.pack(
            "HIL_ACTUATOR_CONTROLS", mav.srcSystem, mav.srcComponent, (int(time_us), controls, mode, flags), mav.seq
        )
    return mav.hil_actuator_controls_encode(int(time_us), controls, mode, flags).pack(mav)


def decode_command(msg) -> WireCommand:
    """Unpack HIL_ACTUATOR_CONTROLS into SI units (no range checks here). Once per step in the
    plant: the frozen dataclasses are filled directly (as :func:`actuator_command` does)."""
    c = msg.controls
    cmd = actuator_command(c[ELEVATOR] * ELEVATOR_FULL_SCALE_RAD, c[THROTTLE] * THROTTLE_FULL_SCALE_PCT, c[SPAN])
    wire = _new_object(WireCommand)
    wire.__dict__.update(
        time_us=int(msg.time_usec),
        command=cmd,
        armed=bool(msg.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        lockstep=bool(msg.flags & HIL_LOCKSTEP_FLAG),
    )
    return wire


@dataclass(frozen=True)
class PlantIdentity:
    """Who sends the steps: a random id per plant run, and whether it runs in lockstep."""

    run_id: int
    lockstep: bool

    @property
    def custom_mode(self) -> int:
        return (self.run_id & (LOCKSTEP_BIT - 1)) | (LOCKSTEP_BIT if self.lockstep else 0)

    @classmethod
    def from_heartbeat(cls, hb) -> PlantIdentity:
        return cls(int(hb.custom_mode) & (LOCKSTEP_BIT - 1), bool(int(hb.custom_mode) & LOCKSTEP_BIT))


def encode_identity(mav: mavlink.MAVLink, identity: PlantIdentity) -> bytes:
    """The plant's HEARTBEAT: its identity, at 1 Hz and at the head of the steps that carry it."""
    fields = (
        mavlink.MAV_TYPE_FIXED_WING,
        mavlink.MAV_AUTOPILOT_INVALID,
        0,
        identity.custom_mode,
        mavlink.MAV_STATE_ACTIVE,
        3,
    )  # mavlink_version 3: heartbeat_encode's default
    if fast_codec(mav):
        return fastlink.pack("HEARTBEAT", mav.srcSystem, mav.srcComponent, fields, mav.seq)
    return mav.heartbeat_encode(*fields).pack(mav)


@dataclass(frozen=True)
class SimState:
    """What the plant reports after a step, SI units (sensor values, noise included)."""

    time_us: int
    airspeed_m_s: float
    alpha_rad: float
    theta_rad: float
    q_rad_s: float
    alt_m: float
    heading_rad: float
    lat_deg: float
    lon_deg: float
    vel_ned_m_s: tuple[float, float, float]
    accel_body_m_s2: tuple[float, float, float]  # specific force, body axes
    ind_airspeed_m_s: float
    actuators: ActuatorCommand  # actual positions
    # who sent it (the step's HEARTBEAT); not part of the state, so two runs' states compare equal
    plant: PlantIdentity | None = field(default=None, compare=False)

    @property
    def state(self) -> tuple[float, float, float, float, float]:
        """[V, alpha, theta, q, h] in the model's index-map order."""
        return (self.airspeed_m_s, self.alpha_rad, self.theta_rad, self.q_rad_s, self.alt_m)


def pitch_heading_quaternion(theta_rad: float, heading_rad: float) -> list[float]:
    """Quaternion [w, x, y, z] (body to NED) for zero roll, pitch theta, yaw heading (NaN if either is not finite)."""
    if not (math.isfinite(theta_rad) and math.isfinite(heading_rad)):
        return [math.nan] * 4
    ct, st = math.cos(theta_rad / 2), math.sin(theta_rad / 2)
    cp, sp = math.cos(heading_rad / 2), math.sin(heading_rad / 2)
    return [ct * cp, -st * sp, st * cp, ct * sp]


def quaternion_pitch_heading(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float]:
    """Pitch and yaw (rad) of a body-to-NED quaternion (ZYX Euler angles)."""
    sin_pitch = max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx)))
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return math.asin(sin_pitch), yaw


def state_velocity_ned(airspeed_m_s: float, gamma_rad: float, heading_rad: float) -> tuple[float, float, float]:
    """NED velocity for flight along ``heading`` at flight-path angle gamma (no wind)."""
    horizontal = airspeed_m_s * math.cos(gamma_rad)
    north, east = along_track_offset_m(horizontal, heading_rad)
    return north, east, -airspeed_m_s * math.sin(gamma_rad)


def indicated_airspeed_m_s(true_airspeed_m_s: float, rho_kg_m3: float) -> float:
    """Equivalent (indicated) airspeed from true airspeed and density."""
    return true_airspeed_m_s * math.sqrt(rho_kg_m3 / _RHO_SEA_LEVEL)


FLOAT32_MAX = 3.4028234663852886e38


def f32(v: float) -> float:
    """``v`` as a MAVLink float field can carry it: beyond float32's range it becomes +-inf."""
    return v if abs(v) <= FLOAT32_MAX or v != v else math.copysign(math.inf, v)


def sanitized(msg):
    """``msg`` with every float field in float32 range (see :func:`f32`), so that it packs."""
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        if ftype in ("float", "double"):
            value = getattr(msg, name)
            setattr(msg, name, [f32(v) for v in value] if isinstance(value, list) else f32(value))
    return msg


_STATUS = mavlink.MAVLink_actuator_output_status_message
_ACTUATOR_OUTPUTS = dict(zip(_STATUS.ordered_fieldnames, _STATUS.array_lengths))["actuator"]
_UNUSED_OUTPUTS = (0.0,) * (_ACTUATOR_OUTPUTS - len(ACTUATOR_CHANNELS))
MILLI_G_PER_M_S2 = 1000.0 / STANDARD_GRAVITY_M_S2


# HIL_STATE_QUATERNION's integer fields' bounds, in wire order (lat .. zacc): degE7, mm, cm/s, mG
STATE_INT_LOWS = (-LAT_E7_LIMIT, -LON_E7_LIMIT, INT32_MIN, *(INT16_MIN,) * 3, 0, 0, *(INT16_MIN,) * 3)
STATE_INT_HIGHS = (LAT_E7_LIMIT, LON_E7_LIMIT, INT32_MAX, *(INT16_MAX,) * 3, UINT16_MAX, UINT16_MAX, *(INT16_MAX,) * 3)


def _state_ints(s: SimState) -> tuple[int, ...]:
    """HIL_STATE_QUATERNION's integer fields, in wire order (lat .. zacc), through the wire units
    (lat_e7, lon_e7, m_to_mm, m_s_to_cm_s, clamp_int: the same products and bounds, in one call)."""
    vn, ve, vd = s.vel_ned_m_s
    ax, ay, az = s.accel_body_m_s2
    g = MILLI_G_PER_M_S2
    return clamp_ints(
        (
            s.lat_deg * DEG_E7,
            s.lon_deg * DEG_E7,
            s.alt_m * 1000.0,
            vn * 100.0,
            ve * 100.0,
            vd * 100.0,
            s.ind_airspeed_m_s * 100.0,
            s.airspeed_m_s * 100.0,
            ax * g,
            ay * g,
            az * g,
        ),
        STATE_INT_LOWS,
        STATE_INT_HIGHS,
    )


def _fast_state_frames(mav: mavlink.MAVLink, s: SimState, ints: tuple[int, ...]) -> list[bytes] | None:
    """The three state frames with the floats packed as they are: None when one is beyond float32
    (struct refuses it), and :func:`encode_state` packs the :func:`f32` values instead. Every other
    value packs to the same bytes either way, and the message tuples are built flat in wire order
    (these three types have their fields in wire order already: ``tests/test_fastlink.py``)."""
    a, t = s.actuators, s.time_us
    sys_id, comp, seq = mav.srcSystem, mav.srcComponent, mav.seq
    frame = fastlink.frame
    try:
        return [
            frame("AOA_SSA", sys_id, comp, (t, math.degrees(s.alpha_rad), 0.0), seq),
            frame(
                "ACTUATOR_OUTPUT_STATUS",
                sys_id,
                comp,
                (
                    t,
                    ACTIVE_MASK,
                    a.elevator_rad / ELEVATOR_FULL_SCALE_RAD,
                    a.throttle_pct / THROTTLE_FULL_SCALE_PCT,
                    a.xi,
                    *_UNUSED_OUTPUTS,
                ),
                seq,
            ),
            frame(
                "HIL_STATE_QUATERNION",
                sys_id,
                comp,
                (t, *pitch_heading_quaternion(s.theta_rad, s.heading_rad), 0.0, s.q_rad_s, 0.0, *ints),
                seq,
            ),
        ]
    except OverflowError:  # a float beyond float32's range
        return None


def encode_state(mav: mavlink.MAVLink, s: SimState, identity: bytes = b"") -> list[bytes]:
    """The step's messages, in wire order: ``identity`` (the plant's packed HEARTBEAT,
    see :func:`encode_identity`, or b"" for a step that does not carry it), then the three
    state messages (HIL_STATE_QUATERNION last)."""
    ints = _state_ints(s)
    if fast_codec(mav):
        frames = _fast_state_frames(mav, s, ints)
        if frames is not None:
            return [identity, *frames]
    a = s.actuators
    actuator = [0.0] * _ACTUATOR_OUTPUTS
    actuator[ELEVATOR] = f32(a.elevator_rad / ELEVATOR_FULL_SCALE_RAD)
    actuator[THROTTLE] = f32(a.throttle_pct / THROTTLE_FULL_SCALE_PCT)
    actuator[SPAN] = f32(a.xi)
    aoa = (s.time_us, f32(math.degrees(s.alpha_rad)), 0.0)
    status = (s.time_us, ACTIVE_MASK, actuator)
    quaternion = [f32(c) for c in pitch_heading_quaternion(s.theta_rad, s.heading_rad)]
    hil = (s.time_us, quaternion, 0.0, f32(s.q_rad_s), 0.0, *ints)
    if fast_codec(mav):
        sys_id, comp, seq = mav.srcSystem, mav.srcComponent, mav.seq
        return [
            identity,
            fastlink.pack("AOA_SSA", sys_id, comp, aoa, seq),
            fastlink.pack("ACTUATOR_OUTPUT_STATUS", sys_id, comp, status, seq),
            fastlink.pack("HIL_STATE_QUATERNION", sys_id, comp, hil, seq),
        ]
    return [
        identity,
        mav.aoa_ssa_encode(*aoa).pack(mav),
        mav.actuator_output_status_encode(*status).pack(mav),
        mav.hil_state_quaternion_encode(*hil).pack(mav),
    ]


def decode_state(hil, aoa, actuator_status, plant: PlantIdentity | None = None) -> SimState:
    """SI state from one step's HIL_STATE_QUATERNION, AOA_SSA and ACTUATOR_OUTPUT_STATUS. Once per
    step in the autopilot: the SimState is filled directly, equal in every way to ``SimState(...)``
    (its fourteen frozen ``object.__setattr__`` calls cost more than the decoding)."""
    theta, heading = quaternion_pitch_heading(*hil.attitude_quaternion)
    act = actuator_status.actuator
    g_per_milli = STANDARD_GRAVITY_M_S2 / 1000.0
    state = _new_object(SimState)
    state.__dict__.update(
        time_us=int(hil.time_usec),
        airspeed_m_s=cm_s_to_m_s(hil.true_airspeed),
        alpha_rad=math.radians(aoa.AOA),
        theta_rad=theta,
        q_rad_s=hil.pitchspeed,
        alt_m=mm_to_m(hil.alt),
        heading_rad=heading,
        lat_deg=e7_to_deg(hil.lat),
        lon_deg=e7_to_deg(hil.lon),
        vel_ned_m_s=(cm_s_to_m_s(hil.vx), cm_s_to_m_s(hil.vy), cm_s_to_m_s(hil.vz)),
        accel_body_m_s2=(hil.xacc * g_per_milli, hil.yacc * g_per_milli, hil.zacc * g_per_milli),
        ind_airspeed_m_s=cm_s_to_m_s(hil.ind_airspeed),
        actuators=actuator_command(
            act[ELEVATOR] * ELEVATOR_FULL_SCALE_RAD, act[THROTTLE] * THROTTLE_FULL_SCALE_PCT, act[SPAN]
        ),
        plant=plant,
    )
    return state


def latlon_on_track(
    home_lat_deg: float, home_lon_deg: float, distance_m: float, heading_rad: float
) -> tuple[float, float]:
    """Position after flying ``distance_m`` along ``heading`` from home."""
    north, east = along_track_offset_m(distance_m, heading_rad)
    return offset_latlon_deg(home_lat_deg, home_lon_deg, north, east)


class StepAssembler:
    """Collects one step's sim-link messages; returns the SimState when the step closes.

    Only frames from the plant's system and component count; a step is whole when its
    datagram carried AOA_SSA and ACTUATOR_OUTPUT_STATUS before HIL_STATE_QUATERNION and the
    plant's identity is known: from the step's own HEARTBEAT or the last one heard from the
    plant (the plant puts it into every step until the peer has answered one of this run,
    then once per IDENTITY_EVERY_STEPS steps, and it sends it at 1 Hz besides: see
    ``sitl_plant.server``). It also keeps the plant's STATUSTEXTs and counts what it dropped,
    so a receiver in any loop (blocking client, autopilot select loop) shares one parser.
    Clean datagrams go through the precompiled parser (:func:`parse_sim_datagram`).
    """

    def __init__(
        self, mav: mavlink.MAVLink | None = None, source: tuple[int, int] | None = (PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
    ):
        self.mav = mav or new_mavlink(1, 1)
        self.source = source
        self._pending: dict[str, object] = {}
        self.statustexts: list[str] = []
        self.bad_frames = 0
        self.foreign_frames = 0  # valid frames from another system/component
        self.incomplete_steps = 0  # a closing message without the rest of its step (or no identity yet)
        self.last_heartbeat = None
        self.identity: PlantIdentity | None = None
        # a datagram of the three state frames alone (every step but those that carry the identity) in one
        # kernel call, with the same SimState (morph_core.kernels.state_frames); anything else as below
        self._decoder = None
        if source is not None and fast_codec(self.mav) and kernels.enabled():
            from .kernels.state_frames import StateDecoder

            self._decoder = StateDecoder(source)

    def feed(self, data: bytes) -> list[SimState]:
        """Parse a datagram; return the steps it completed (usually zero or one)."""
        self._pending.clear()  # a step never spans datagrams
        if self._decoder is not None and self.identity is not None:
            state = self._decoder.decode(data, self.identity)
            if state is not None:
                return [state]
        steps = []
        for msg in parse_sim_datagram(self.mav, data):
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.bad_frames += 1
                continue
            if self.source is not None and (msg.get_srcSystem(), msg.get_srcComponent()) != self.source:
                self.foreign_frames += 1
                continue
            if kind == "STATUSTEXT":
                self.statustexts.append(msg.text)
                del self.statustexts[:-100]
            elif kind == "HEARTBEAT":
                self.last_heartbeat = msg
                self.identity = PlantIdentity.from_heartbeat(msg)
            elif kind == STEP_CLOSING_MESSAGE:
                p = self._pending
                if "AOA_SSA" in p and "ACTUATOR_OUTPUT_STATUS" in p and self.identity is not None:
                    steps.append(decode_state(msg, p["AOA_SSA"], p["ACTUATOR_OUTPUT_STATUS"], self.identity))
                else:
                    self.incomplete_steps += 1
                p.clear()
            elif kind in ("AOA_SSA", "ACTUATOR_OUTPUT_STATUS"):
                self._pending[kind] = msg
        return steps
