"""Hostile input on every link: no handler raises, the vehicle keeps flying, parameters and mission stay.

The frames come from :mod:`gcs_tools.bench.hostile` (the reliability benchmark sends 100 000
per link; the suite sends fewer). Each valid-CRC frame of a handled type carries at least one
field that is hostile for it, so none may change a parameter or the stored mission.
"""

import math
import socket
import struct
import time

import pytest
from conftest import PATIENCE_S
from pymavlink.dialects.v20 import ardupilotmega as M
from vehicle_doubles import small_mission, trim_step

from gcs_tools.bench.hostile import GCS_TYPES, HostileGcs, HostilePlant
from morph_core.simlink import (
    PLANT_COMPONENT_ID,
    PLANT_SYSTEM_ID,
    ActuatorCommand,
    PlantIdentity,
    encode_identity,
    encode_state,
    new_mavlink,
)

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")


def _readable(sock) -> bool:
    import select

    return bool(select.select([sock], [], [], 0)[0])


@pytest.fixture(scope="module")
def trims():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.trim_cache import TrimCache
    from morph_core.airframe import load_airframe

    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


@pytest.fixture
def loop_in_process(tmp_path, trims):
    """The real vehicle loop and services, in process, with a udpin link nobody listens to."""
    from autopilot.gcs.links import open_link
    from autopilot.loop import AutopilotLoop
    from autopilot.mission import MissionStore
    from autopilot.params import ParamStore
    from autopilot.vehicle import Vehicle

    params = ParamStore(tmp_path / "params.json")
    missions = MissionStore(tmp_path / "mission.json")
    vehicle = Vehicle(trims.airframe, params, missions)
    link = open_link("udpin:127.0.0.1:0")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        plant_port = s.getsockname()[1]
    loop = AutopilotLoop(vehicle, [link], f"udpout:127.0.0.1:{plant_port}")
    yield loop, link
    loop.close()


def test_every_handled_message_type_with_hostile_fields_in_process(loop_in_process):
    """1000 valid-CRC frames of each handled type, plus damaged frames and junk: no handler raises."""
    loop, link = loop_in_process
    v = loop.v
    v.missions.replace(small_mission())
    v.params.set("LQR_Q_V", 210.0)
    identity = PlantIdentity(7, True)
    t_us = 0
    loop._control(trim_step(t_us, identity), time.monotonic(), time.perf_counter())
    assert v.set_mode(15).ok and v.arm().ok
    params_before = dict(v.params.values)
    target_before, xi_before = v.target, v.xi_override
    rates_before = dict(loop.schedules.for_link(link).interval_s)
    hostile = HostileGcs(seed=11)
    parser = new_mavlink(255, 190)

    def feed(data: bytes) -> None:
        for msg in link.parse(data):
            loop._handle_gcs(link, msg)

    from morph_core.simlink import parse_datagram

    for kind in GCS_TYPES:
        for _ in range(1000):
            frame = hostile.frame(kind)
            assert parse_datagram(parser, frame)[0].get_type() == kind
            feed(frame)
        t_us += 10_000
        loop._control(trim_step(t_us, identity), time.monotonic(), time.perf_counter())
        loop._housekeeping(time.monotonic())
    for _ in range(3000):
        feed(hostile.damaged())
        feed(hostile.junk())
    for _ in range(200):  # let any started upload or parameter stream run out
        loop._housekeeping(time.monotonic() + 10.0)
    assert loop.faults.as_dict() == {}, "a handler raised"
    assert v.params.values == params_before
    assert v.missions.items == small_mission()
    assert v.armed and v.mode == 15, "a hostile frame disarmed the vehicle or changed its mode"
    assert (v.target, v.xi_override) == (target_before, xi_before), "a hostile frame moved a target"
    assert loop.schedules.for_link(link).interval_s == rates_before, "a hostile frame changed a stream rate"


def test_command_int_forms_of_every_command(loop_in_process):
    """COMMAND_INT carries x, y, z instead of param5..7: each handled command works in that form."""
    loop, link = loop_in_process
    v = loop.v
    loop._control(trim_step(0, PlantIdentity(3, True)), time.monotonic(), time.perf_counter())
    mav = M.MAVLink(None, 255, 190)
    v.set_mode(15)
    v.arm()
    for span_value, expected in ((0.0, 0.5), (1.0, 1.0), (-1.0, 0.0)):
        frame = mav.command_int_encode(
            1, 1, 0, M.MAV_CMD_DO_SET_ACTUATOR, 0, 0, span_value, math.nan, math.nan, math.nan, 0, 0, 0.0
        ).pack(mav)
        for msg in link.parse(frame):
            loop._handle_gcs(link, msg)
        assert v.xi_override == pytest.approx(expected)
    frame = mav.command_int_encode(
        1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_DO_CHANGE_ALTITUDE, 0, 0, 30.0, 0, 0, 0, 0, 0, 0.0
    ).pack(mav)
    for msg in link.parse(frame):
        loop._handle_gcs(link, msg)
    assert v.target.alt_m == pytest.approx(5030.0)
    assert loop.faults.as_dict() == {}


def _wait_armed_flying(g, timeout_s=10.0):
    hud = g.recv("VFR_HUD", timeout_s)
    return hud is not None and abs(hud.airspeed - 40.0) < 1.5 and abs(hud.alt - 5000.0) < 10.0


@pytest.mark.process
@pytest.mark.slow
def test_hostile_datagrams_on_both_gcs_socket_kinds(sitl):
    """20 000 hostile datagrams at the udpin link and 20 000 at a udpout link's socket, in flight."""
    s = sitl("--gcs", "udpin:127.0.0.1:0", plant_args=TRIMMED)
    g = s.client
    g.mission_upload(small_mission())
    g.param_set("LQR_Q_V", 210.0)
    g.set_mode("GUIDED")
    g.arm()
    before = {name: pv.value for name, pv in g.param_list().items()}
    hostile = HostileGcs(seed=3)
    udpin = ("127.0.0.1", s.autopilot.listening_port())
    (udpout_addr,) = g.conn.clients if hasattr(g.conn, "clients") else (None,)
    # A blocking socket: a burst from a non-blocking one can fail with EAGAIN at the sender.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        for i in range(20_000):
            raw.sendto(hostile.datagram()[0], udpin)
            if i % 64 == 0:
                time.sleep(0.001)  # hostile, not a flood: the flood test is elsewhere
    for i in range(20_000):  # from the GCS's own address to the vehicle's udpout socket
        g.conn.port.sendto(hostile.datagram()[0], udpout_addr)
        if i % 64 == 0:
            time.sleep(0.001)
    time.sleep(2.0)  # half-started uploads time out, parameter streams finish
    assert s.autopilot.alive() and s.plant.alive()
    after = {name: pv.value for name, pv in g.param_list().items()}
    assert after == before
    assert g.mission_download() == small_mission()
    hb = g.recv("HEARTBEAT", 3.0)
    assert hb is not None and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert _wait_armed_flying(g)


class FakePlant:
    """A socket the autopilot takes for its plant: it answers commands with hostile steps."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
        self.identity = PlantIdentity(42, True)
        self.peer = None

    def good_step(self, t_us: int) -> bytes:
        return b"".join(
            encode_state(self.mav, trim_step(t_us, self.identity), encode_identity(self.mav, self.identity))
        )

    def recv(self):
        try:
            data, self.peer = self.sock.recvfrom(65535)
            return data
        except TimeoutError:
            return None

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            self.sock.sendto(data, self.peer)

    def close(self):
        self.sock.close()


@pytest.mark.process
def test_hostile_steps_from_the_plant_side_never_stop_the_autopilot(tmp_path):
    """NaN, infinite and absurd states, incomplete and replayed steps, junk, with zenoh on (flight batches)."""
    from gcs_tools.client.gcs_client import GcsClient
    from gcs_tools.sitl.launch import AutopilotProcess

    plant = FakePlant()
    hostile = HostilePlant(seed=5)
    try:
        with (
            GcsClient("udpin:127.0.0.1:0") as g,
            AutopilotProcess(
                plant.port, tmp_path, "--no-default-gcs", "--gcs", f"udpout:127.0.0.1:{g.local_port}"
            ) as ap,
        ):
            assert plant.recv() is not None  # its hello
            t = 0
            plant.send(plant.good_step(t))
            g.wait_heartbeat(5.0)
            g.set_mode("GUIDED")
            g.arm(force=True)
            sent = 0
            deadline = time.monotonic() + 60.0
            while sent < 2000 and time.monotonic() < deadline:
                data = plant.recv()
                if data is None:
                    plant.send(plant.good_step(t))
                    continue
                t += 10_000
                kind = sent % 4
                if kind == 0:
                    plant.send(hostile.step(t))  # hostile values (NaN, inf, absurd), some incomplete
                elif kind == 1:
                    plant.send(plant.good_step(max(0, t - 50_000)))  # a replayed old step: dropped
                    plant.send(plant.good_step(t))
                elif kind == 2:
                    plant.send(hostile.junk())
                    plant.send(plant.good_step(t))
                else:
                    plant.send(plant.good_step(t))
                sent += 1
            assert sent == 2000, f"the autopilot stopped answering after {sent} steps"
            assert ap.alive()
            hb = g.recv("HEARTBEAT", 3.0)
            assert hb is not None and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
            assert not any("restarted" in text for text in g.statustexts), "a replayed step read as a restart"
    finally:
        plant.close()


@pytest.mark.process
def test_hostile_commands_to_the_plant(plant_process):
    """The pinned peer sends commands with NaN/inf/absurd channels, times, flags, and junk: the plant
    keeps stepping exactly once per answer to its current state."""
    from gcs_tools.sitl.simclient import SimClient

    plant = plant_process()
    hostile = HostilePlant(seed=9)
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        s = c.hello()
        for i in range(3000):
            c.send(hostile.command(c.mav, s.time_us))
            c.send(hostile.junk())
            if i % 10 == 0:
                s = c.step(ActuatorCommand(-0.289, 42.62, 0.2))
        time.sleep(0.2)
        while c.sock.recv_into(bytearray(65535)) if _readable(c.sock) else False:
            pass  # drop the replies to the barrage
        now = c.hello()
        after = c.step(ActuatorCommand(-0.289, 42.62, 0.2))
        assert after.time_us == now.time_us + 10_000, "one answer to the current state, one step"
        assert all(math.isfinite(v) for v in after.state)
    assert plant.alive()


def test_mission_start_accepts_only_items_of_the_mission(loop_in_process):
    loop, link = loop_in_process
    v = loop.v
    v.missions.replace(small_mission())
    acks = []
    loop.out.reply = lambda l, m: acks.append(m) if m.get_type() == "COMMAND_ACK" else None
    mav = M.MAVLink(None, 255, 190)
    for first, ok in (
        (1e38, False),
        (math.nan, False),
        (-5.0, False),
        (3.0, False),
        (1.5, False),
        (2.0, True),
        (0.0, True),
    ):
        frame = mav.command_long_encode(1, 1, M.MAV_CMD_MISSION_START, 0, first, 0, 0, 0, 0, 0, 0).pack(mav)
        for msg in link.parse(frame):
            loop._handle_gcs(link, msg)
        result = acks[-1].result
        assert (result == M.MAV_RESULT_ACCEPTED) == ok, f"MISSION_START {first}: result {result}"
    assert v.mission_current == 1


@pytest.fixture
def signed_loop_in_process(tmp_path, trims):
    """The vehicle loop with MAVLink signing on, one ordinary udpin link."""
    from autopilot.gcs.links import open_link
    from autopilot.gcs.signing import Signing
    from autopilot.loop import AutopilotLoop
    from autopilot.mission import MissionStore
    from autopilot.params import ParamStore
    from autopilot.vehicle import Vehicle

    vehicle = Vehicle(trims.airframe, ParamStore(tmp_path / "params.json"), MissionStore(tmp_path / "mission.json"))
    signing = Signing(tmp_path / "signing.json")
    signing.set_key(SIGNING_KEY)
    link = open_link("udpin:127.0.0.1:0", signing=signing)
    loop = AutopilotLoop(vehicle, [link], "udpout:127.0.0.1:9", signing=signing)
    yield loop, link
    loop.close()


SIGNING_KEY = bytes(range(200, 232))


def test_hostile_frames_signed_unsigned_wrong_key_and_replayed(signed_loop_in_process):
    """Every handled type with hostile fields (SETUP_SIGNING included), signed with the key, unsigned,
    with another key, replayed, and signed frames cut or bit-flipped in the signature: no handler
    raises, only the key holder's frames reach the handlers, and no refused one changes anything."""
    from gcs_tools.bench.hostile import SignedGcs

    loop, link = signed_loop_in_process
    v = loop.v
    v.missions.replace(small_mission())
    v.params.set("LQR_Q_V", 210.0)
    identity = PlantIdentity(9, True)
    loop._control(trim_step(0, identity), time.monotonic(), time.perf_counter())
    assert v.set_mode(15).ok and v.arm().ok
    params_before = dict(v.params.values)
    hostile = HostileGcs(seed=21)
    holder = SignedGcs(SIGNING_KEY, seed=22)
    admitted = 0

    def feed(data: bytes) -> int:
        msgs = link.parse(data)
        for msg in msgs:
            loop._handle_gcs(link, msg)
        return len(msgs)

    for kind in GCS_TYPES:
        for _ in range(200):
            msg = hostile.message(kind)
            try:
                signed = holder.signed(msg)
            except (struct.error, OverflowError, ValueError, TypeError):
                continue  # a field pymavlink cannot pack: no frame to send
            admitted += feed(signed)
            assert feed(holder.unsigned(msg)) == 0
            assert feed(holder.wrong_key(msg)) == 0
            assert feed(holder.replay()) == 0
            cut = bytearray(signed)
            cut[-1 - hostile.rng.randrange(6)] ^= 1 << hostile.rng.randrange(8)
            assert feed(bytes(cut)) == 0  # one bit of the signature flipped
            assert feed(signed[: -hostile.rng.randrange(1, 13)]) == 0  # signature block cut short
    assert admitted > 3000
    for _ in range(200):
        loop._housekeeping(time.monotonic() + 10.0)
    faults = {k: n for k, n in loop.faults.as_dict().items() if not k.startswith("signing: ")}
    assert faults == {}, "a handler raised"
    assert v.params.values == params_before
    assert v.missions.items == small_mission()
    assert v.armed and v.mode == 15
    assert loop.signing.key == SIGNING_KEY, "a SETUP_SIGNING from an ordinary link changed the key"


def test_hostile_sim_link_bytes_through_the_precompiled_parser():
    """The sim link parses with morph_core.fastlink first: hostile steps, commands and junk must give
    what pymavlink alone gives (the fast parser declines anything but clean frames), never raise, and
    the step assembler must count them as before."""
    from morph_core import fastlink
    from morph_core.simlink import StepAssembler, parse_datagram, parse_sim_datagram

    hostile = HostilePlant(seed=13)
    mav = new_mavlink(1, 1)
    fast_asm, slow_asm = StepAssembler(), StepAssembler()
    slow_asm._decoder = None  # the compiled state decoder (kernels.state_frames) on one side only
    assert fast_asm._decoder is not None
    slow_parse = fastlink.parse
    identity = PlantIdentity(4, True)
    decoded = 0
    for k in range(3000):
        kind = k % 3
        data = (
            hostile.step(k * 10_000, identity)
            if kind == 0
            else hostile.command(mav, k * 10_000)
            if kind == 1
            else hostile.junk()
        )
        fast = parse_sim_datagram(new_mavlink(1, 25), data)
        slow = parse_datagram(new_mavlink(1, 25), data)
        assert [m.get_type() for m in fast] == [m.get_type() for m in slow]
        fast_steps = fast_asm.feed(data)
        fastlink.parse = lambda d, n: None
        try:
            slow_steps = slow_asm.feed(data)
        finally:
            fastlink.parse = slow_parse
        assert [repr(s) for s in fast_steps] == [repr(s) for s in slow_steps]
        decoded += bool(fast_steps) and data[7] != 0  # a step without the identity in front
    assert decoded > 300, "the compiled decoder took too few steps to be tested here"
    assert (fast_asm.bad_frames, fast_asm.foreign_frames, fast_asm.incomplete_steps) == (
        slow_asm.bad_frames,
        slow_asm.foreign_frames,
        slow_asm.incomplete_steps,
    )


def test_hostile_actuator_positions_from_the_plant_in_process(tmp_path, trims):
    """NaN, infinite and absurd measured actuator positions: the actuator monitor neither raises nor makes the
    commands non-finite, and what it publishes stays finite (a healthy span after them is not called stuck)."""
    import dataclasses
    import random

    from autopilot.mission import MissionStore
    from autopilot.params import ParamStore
    from autopilot.status import GUIDED
    from autopilot.vehicle import Vehicle

    v = Vehicle(trims.airframe, ParamStore(tmp_path / "p.json"), MissionStore(tmp_path / "m.json"))
    ident = PlantIdentity(7, True)
    rng = random.Random(11)
    bad = (math.nan, math.inf, -math.inf, 1e300, -1e300, 5.0, -5.0)
    base = trim_step(0, ident)
    assert v.on_step(base, 0.0) is None
    assert v.set_mode(GUIDED).ok and v.arm(force=True).ok
    for k in range(1, 1500):
        t_us = k * 10_000
        pos = [-0.289, 42.62, 0.2]
        if k < 1000 and rng.random() < 0.4:
            pos[rng.randrange(3)] = rng.choice(bad)
        sim = dataclasses.replace(base, time_us=t_us, actuators=ActuatorCommand(*pos))
        cmd = v.on_step(sim, k * 0.01)
        assert cmd is not None
        assert all(math.isfinite(c) for c in (cmd.elevator_rad, cmd.throttle_pct, cmd.xi)), (k, cmd)
    for name in ("ACT_STATE", "ACT_SPAN_HELD", "ACT_SPAN_RATE"):
        assert math.isfinite(v.params.get(name))


def test_hostile_datagrams_from_the_vehicle_s_address_never_cost_the_client_the_frame_behind_them():
    """Junk, damaged and cut frames, datagrams of hundreds of frames: each followed by a good heartbeat, which
    the client must read whole, every time (each datagram is parsed from a clean parser)."""
    from gcs_tools.client.gcs_client import GcsClient

    hostile = HostileGcs(seed=11, sysid=1)
    vehicle = M.MAVLink(None, 1, 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, GcsClient("udpin:127.0.0.1:0") as g:
        dest = ("127.0.0.1", g.local_port)

        def beat(n: int) -> None:
            hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, 0, 100_000 + n, 3, 3)
            sock.sendto(hb.pack(vehicle), dest)

        beat(0)
        g.wait_heartbeat(5.0)
        kinds = {}
        for n in range(1, 301):
            data, kind = hostile.datagram(valid_share=0.2)
            kinds[kind] = kinds.get(kind, 0) + 1
            sock.sendto(data, dest)
            beat(n)
            got = g.recv("HEARTBEAT", 2.0, cond=lambda m, n=n: m.custom_mode == 100_000 + n)
            assert got is not None, f"the heartbeat behind a {kind} datagram was lost ({n})"
    assert kinds.get("damaged", 0) > 50 and kinds.get("junk", 0) > 50
