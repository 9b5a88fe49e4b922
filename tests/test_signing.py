"""MAVLink 2 signing in the vehicle: keys, the state file, frames out, and what is admitted in.

The in-process tests run the real vehicle loop and services; the frames come from
:class:`gcs_tools.bench.hostile.SignedGcs`: requests that change the vehicle when admitted,
signed with the key, unsigned, signed with another key, or replayed.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.gcs.links import LinkError, open_link
from autopilot.gcs.signing import NEW_STREAM_WINDOW_TICKS, SIGNING_FILE, Signing
from gcs_tools.bench.hostile import EFFECTIVE_KINDS, HostileGcs, SignedGcs
from morph_core.mission_item import MissionItem
from morph_core.signing import (
    MAX_TIMESTAMP,
    SigningError,
    clock_ticks,
    key_from_passphrase,
    key_id,
    loggable,
    read_key_file,
    signature_fields,
    signature_ok,
    write_key_file,
)
from morph_core.simlink import PlantIdentity, new_mavlink, parse_datagram

KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))


# --- keys and the state file -----------------------------------------------------------


def test_key_file_round_trip_is_private(tmp_path):
    path = tmp_path / "gcs.key"
    write_key_file(path, KEY)
    assert read_key_file(path) == KEY
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert key_from_passphrase("fly safe") == key_from_passphrase("fly safe") != key_from_passphrase("fly safer")
    assert len(key_id(KEY)) == 8 and KEY.hex()[:8] not in key_id(KEY)


@pytest.mark.parametrize("content", [b"", b"\n", b"00" * 31, b"zz" * 32, b"00" * 32, b"\xff\xfe" * 40, b"01" * 33, KEY])
def test_unusable_key_files_are_refused_with_a_reason(tmp_path, content):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(SigningError, match="signing key file"):
        read_key_file(path)
    with pytest.raises(SigningError, match="cannot read"):
        read_key_file(tmp_path / "missing.key")


def test_state_persists_key_timestamp_and_streams(tmp_path):
    path = tmp_path / SIGNING_FILE
    s = Signing(path)
    assert not s.enabled
    s.set_key(KEY)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    gcs = SignedGcs(KEY, seed=1)
    msg = parse_datagram(new_mavlink(1, 1), gcs.signed(gcs.request("PARAM_SET")))[0]
    assert s.admit(msg)
    s.flush()
    again = Signing.load(path)
    assert again.enabled and again.key == KEY
    assert again.timestamp >= s.timestamp - 1
    assert again.streams == s.streams and again.floor == s.accepted_max
    assert not again.admit(msg), "a frame accepted before the restart is a replay after it"


@pytest.mark.parametrize(
    "doc",
    [
        "{",
        "[]",
        '{"format": 2}',
        '{"format": 1, "key": "zz"}',
        '{"format": 1, "key": "00"}',
        '{"format": 1, "key": "' + "00" * 32 + '"}',
        '{"format": 1, "key": null, "timestamp": -1}',
        '{"format": 1, "key": null, "timestamp": NaN}',
        '{"format": 1, "key": null, "timestamp": 1e400}',
        '{"format": 1, "key": null, "streams": [[1, 2]]}',
        '{"format": 1, "key": null, "streams": [[1, 2, 999, 4]]}',
        '{"format": 1, "key": null, "streams": "abc"}',
        '{"format": 1, "key": 5}',
        '{"format": 1, "key": null, "accepted_max": ' + str(MAX_TIMESTAMP + 1) + "}",
    ],
)
def test_a_damaged_state_file_stops_the_start_instead_of_dropping_the_key(tmp_path, doc):
    path = tmp_path / SIGNING_FILE
    path.write_text(doc)
    with pytest.raises(SigningError, match="remove it"):
        Signing.load(path)


def test_the_all_zero_key_turns_signing_off(tmp_path):
    s = Signing(tmp_path / SIGNING_FILE)
    s.set_key(KEY)
    s.set_key(bytes(32))
    assert not s.enabled
    assert json.loads((tmp_path / SIGNING_FILE).read_text())["key"] is None


# --- frames out ----------------------------------------------------------------------------


def test_every_frame_out_is_signed_and_timestamps_rise_across_links(tmp_path):
    s = Signing(None)
    s.set_key(KEY)
    links = [open_link("udpin:127.0.0.1:0", signing=s, link_id=i) for i in range(3)]
    try:
        stamps = []
        for i in range(30):
            link = links[i % 3]
            frame = link.pack(M.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3))
            assert frame[2] & M.MAVLINK_IFLAG_SIGNED and signature_ok(KEY, frame)
            link_id, ts = signature_fields(frame)
            assert link_id == i % 3
            stamps.append(ts)
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        assert stamps[0] >= clock_ticks() - 100_000
        s.remove_key()
        frame = links[0].pack(M.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3))
        assert not frame[2] & M.MAVLINK_IFLAG_SIGNED
    finally:
        for link in links:
            link.close()


def test_logs_get_no_signature_and_no_setup_signing():
    gcs = SignedGcs(KEY)
    frame = gcs.signed(gcs.request("PARAM_SET"))
    kept = loggable(frame)
    assert len(kept) == len(frame) - 13 and not kept[2] & M.MAVLINK_IFLAG_SIGNED
    (plain,) = parse_datagram(new_mavlink(1, 1), kept)
    (orig,) = parse_datagram(new_mavlink(1, 1), frame)
    assert plain.get_type() == "PARAM_SET" and plain.to_dict() == orig.to_dict()
    setup = M.MAVLink_setup_signing_message(1, 1, list(KEY), 5).pack(M.MAVLink(None, 255, 190))
    assert loggable(setup) is None
    for junk in (b"", b"\xfd", b"\xfe\x00\x00", bytes(range(40))):
        loggable(junk)


# --- frames in: the vehicle loop ------------------------------------------------------------


@pytest.fixture(scope="module")
def trims():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.trim_cache import TrimCache
    from morph_core.airframe import load_airframe

    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


def _trim_step(t_us: int):
    from morph_core.simlink import ActuatorCommand, SimState

    return SimState(
        t_us,
        40.0,
        0.1257,
        0.1257,
        0.0,
        5000.0,
        0.0,
        47.4,
        8.5,
        (40.0, 0.0, 0.0),
        (0.0, 0.0, -9.8),
        35.0,
        ActuatorCommand(-0.289, 42.62, 0.2),
        plant=PlantIdentity(7, True),
    )


@pytest.fixture
def signed_loop(tmp_path, trims):
    """The vehicle loop with signing on: links 0 and 1 ordinary, link 2 secure."""
    from autopilot.loop import AutopilotLoop
    from autopilot.mission import MissionStore
    from autopilot.params import ParamStore
    from autopilot.vehicle import Vehicle

    vehicle = Vehicle(trims.airframe, ParamStore(tmp_path / "params.json"), MissionStore(tmp_path / "mission.json"))
    signing = Signing(tmp_path / SIGNING_FILE)
    signing.set_key(KEY)
    links = [open_link("udpin:127.0.0.1:0", signing=signing, link_id=i, secure=i == 2) for i in range(3)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        plant_port = s.getsockname()[1]
    loop = AutopilotLoop(vehicle, links, f"udpout:127.0.0.1:{plant_port}", signing=signing)
    texts: list[str] = []
    sent = loop.out.statustext

    def statustext(severity, text, link=None):
        texts.append(text)
        sent(severity, text, link)

    loop.out.statustext = statustext
    loop.texts = texts
    loop._control(_trim_step(0), time.monotonic(), time.perf_counter())
    yield loop
    loop.close()


def _feed(loop, link, frame: bytes) -> int:
    msgs = link.parse(frame)
    for msg in msgs:
        loop._handle_gcs(link, msg)
    return len(msgs)


def _snapshot(loop) -> tuple:
    v = loop.v
    return (
        v.armed,
        v.mode,
        dict(v.params.values),
        list(v.missions.items),
        v.mission_current,
        v.target,
        v.xi_override,
        loop.missions.upload is not None,
    )


def _mission():
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
        MissionItem(1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, z=20.0),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=600.0),
    ]


def test_signed_requests_work_and_unsigned_wrong_key_and_replayed_ones_do_nothing(signed_loop):
    """The goal: 0 of >= 1000 unsigned, wrong-key or replayed COMMAND_LONG, COMMAND_INT, PARAM_SET and
    MISSION_* frames has any effect, while the same requests signed with the key do."""
    loop = signed_loop
    v = loop.v
    a, b = loop.links[0], loop.links[1]
    gcs = SignedGcs(KEY, seed=7)

    # The key holder's requests work (so this test can fail): parameters, modes, arming, mission.
    _feed(loop, a, gcs.signed(M.MAVLink_param_set_message(1, 1, b"LQR_Q_V", 250.0, M.MAV_PARAM_TYPE_REAL32)))
    assert v.params.get("LQR_Q_V") == 250.0
    _feed(loop, a, gcs.signed(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0)))
    _feed(
        loop,
        a,
        gcs.signed(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)),
    )
    assert v.armed and v.mode == 15
    changed = set()
    v.missions.replace(_mission())
    for kind in EFFECTIVE_KINDS * 20:
        if kind == "MISSION_SET_CURRENT":
            v.missions.replace(_mission())  # a clear before it left no item to set
        before = _snapshot(loop)
        _feed(loop, a, gcs.signed(gcs.request(kind)))
        if _snapshot(loop) != before:
            changed.add(kind)
    assert changed >= set(EFFECTIVE_KINDS) - {"MISSION_ITEM_INT"}, "signed requests of every kind change the vehicle"

    # A known state, then >= 1000 hostile frames of every form.
    v.missions.replace(_mission())
    v.params.set("LQR_Q_V", 210.0)
    v.set_mode(15)
    v.arm(force=True)
    loop.missions.upload = None
    before = _snapshot(loop)
    refused_before = dict(loop.signing.counts)
    attacker = SignedGcs(OTHER, seed=8)  # holds another key; also sends unsigned
    sent = {"unsigned": 0, "bad signature": 0, "replayed": 0}
    for i in range(400):
        kind = EFFECTIVE_KINDS[i % len(EFFECTIVE_KINDS)]
        link = (a, b)[i % 2]
        assert _feed(loop, link, gcs.unsigned(gcs.request(kind))) == 0
        assert _feed(loop, link, gcs.wrong_key(gcs.request(kind))) == 0
        assert _feed(loop, link, attacker.signed(attacker.request(kind))) == 0
        assert _feed(loop, link, gcs.replay()) == 0  # on the link it came on, or the other one
        sent["unsigned"] += 1
        sent["bad signature"] += 2
        sent["replayed"] += 1
    total = sum(sent.values())
    assert total >= 1000
    assert _snapshot(loop) == before, "a refused frame changed the vehicle"
    counts = loop.signing.counts
    assert {k: counts[k] - refused_before.get(k, 0) for k in sent} == sent
    # Each refused kind is a fault of its own, reported once.
    faults = loop.faults.as_dict()
    assert faults["signing: unsigned"] >= 400 and faults["signing: bad signature"] >= 800
    assert faults["signing: replayed"] >= 400
    assert sum("refused" in t and ("unsigned" in t or "signature" in t or "replayed" in t) for t in loop.texts) == 3

    # And the key holder still commands the vehicle afterwards.
    _feed(loop, b, gcs.signed(M.MAVLink_param_set_message(1, 1, b"LQR_Q_V", 260.0, M.MAV_PARAM_TYPE_REAL32)))
    assert v.params.get("LQR_Q_V") == 260.0


def test_a_replay_cannot_undo_a_later_request(signed_loop):
    loop = signed_loop
    v = loop.v
    gcs = SignedGcs(KEY, seed=3)
    first = gcs.signed(M.MAVLink_param_set_message(1, 1, b"LQR_Q_H", 300.0, M.MAV_PARAM_TYPE_REAL32))
    second = gcs.signed(M.MAVLink_param_set_message(1, 1, b"LQR_Q_H", 333.0, M.MAV_PARAM_TYPE_REAL32))
    arm = gcs.signed(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0))
    disarm = gcs.signed(
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    )
    clear = gcs.signed(M.MAVLink_mission_clear_all_message(1, 1, M.MAV_MISSION_TYPE_MISSION))
    v.missions.replace(_mission())
    for frame in (first, second, arm, disarm, clear):
        assert _feed(loop, loop.links[0], frame) == 1
    assert v.params.get("LQR_Q_H") == 333.0 and not v.armed and v.missions.items == []
    v.missions.replace(_mission())
    for link in loop.links[:2]:
        for frame in (first, arm, clear):
            assert _feed(loop, link, frame) == 0
    assert v.params.get("LQR_Q_H") == 333.0 and not v.armed and v.missions.items == _mission()


def test_a_forged_future_timestamp_does_not_lock_the_ground_station_out(signed_loop):
    """pymavlink's own check would record the forged frame's timestamp before finding its signature bad."""
    loop = signed_loop
    gcs = SignedGcs(KEY, seed=4)
    assert _feed(loop, loop.links[0], gcs.signed(gcs.request("PARAM_SET"))) == 1
    assert _feed(loop, loop.links[0], gcs.forged_future(gcs.request("PARAM_SET"))) == 0
    assert _feed(loop, loop.links[0], gcs.signed(gcs.request("PARAM_SET"))) == 1


def test_new_streams_must_be_fresh(signed_loop):
    loop = signed_loop
    old = SignedGcs(KEY, seed=5, source=(250, 1))
    old.mav.signing.timestamp = clock_ticks() - NEW_STREAM_WINDOW_TICKS - 100_000  # over a minute behind
    assert _feed(loop, loop.links[0], old.signed(old.request("PARAM_SET"))) == 0
    recent = SignedGcs(KEY, seed=5, source=(251, 1))
    recent.mav.signing.timestamp = clock_ticks() - 30 * 100_000  # 30 s behind: allowed
    assert _feed(loop, loop.links[0], recent.signed(recent.request("PARAM_SET"))) == 1


def test_unsigned_heartbeats_do_not_keep_the_gcs_failsafe_away_but_radio_status_passes(signed_loop):
    loop = signed_loop
    link = loop.links[0]
    plain = M.MAVLink(None, 255, 190)
    holder = SignedGcs(KEY, seed=9)
    heartbeat = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
    address = link.sock.getsockname()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.sendto(heartbeat.pack(plain), address)
        time.sleep(0.05)
        loop._pump_gcs(link, link.sock)
        assert link.last_heartbeat_s is None and link.trusted == set(), "an unsigned sender became trusted"
        assert len(link.peers) == 1, "a keyless listener still gets telemetry"
        gcs.sendto(holder.signed(heartbeat), address)
        time.sleep(0.05)
        loop._pump_gcs(link, link.sock)
        assert link.last_heartbeat_s is not None and len(link.trusted) == 1
    assert [
        m.get_type() for m in link.parse(M.MAVLink_radio_status_message(200, 190, 50, 40, 30, 0, 0).pack(plain))
    ] == ["RADIO_STATUS"]


def test_a_flood_of_refused_senders_cannot_push_the_ground_station_out(signed_loop):
    loop = signed_loop
    link = loop.links[0]
    holder = SignedGcs(KEY, seed=10)
    plain = M.MAVLink(None, 255, 190)
    address = link.sock.getsockname()
    heartbeat = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.sendto(holder.signed(heartbeat), address)
        strangers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(20)]
        try:
            for s in strangers:
                s.sendto(heartbeat.pack(plain), address)
            for _ in range(5):
                time.sleep(0.02)
                loop._pump_gcs(link, link.sock)
            assert ("127.0.0.1", gcs.getsockname()[1]) in link.peers and len(link.peers) == 8
        finally:
            for s in strangers:
                s.close()


def test_setup_signing_only_from_a_secure_link(signed_loop, tmp_path):
    loop = signed_loop
    insecure, secure = loop.links[0], loop.links[2]
    holder = SignedGcs(KEY, seed=6)
    plain = M.MAVLink(None, 255, 190)
    new = bytes(range(50, 82))
    # Unsigned on an ordinary link: refused by signing already; signed with the key: refused as not secure.
    assert _feed(loop, insecure, M.MAVLink_setup_signing_message(1, 1, list(new), 0).pack(plain)) == 0
    assert _feed(loop, insecure, holder.signed(M.MAVLink_setup_signing_message(1, 1, list(new), 0))) == 1
    assert loop.signing.key == KEY
    assert any("SETUP_SIGNING refused: not a secure link" in t for t in loop.texts)
    # From the secure link, unsigned as MAVProxy sends it: the new key, persisted.
    assert _feed(loop, secure, M.MAVLink_setup_signing_message(1, 1, list(new), clock_ticks()).pack(plain)) == 1
    assert loop.signing.key == new
    assert Signing.load(tmp_path / SIGNING_FILE).key == new
    assert _feed(loop, insecure, holder.signed(holder.request("PARAM_SET"))) == 0, "the old key no longer works"
    # Hostile SETUP_SIGNING on the secure link: never a crash, never a 48-bit overflow of the timestamp.
    for frame in (
        M.MAVLink_setup_signing_message(1, 1, [0] * 32, 5).pack(plain),
        M.MAVLink_setup_signing_message(1, 1, list(new), 2**64 - 1).pack(plain),
    ):
        _feed(loop, secure, frame)
    assert loop.signing.key == new and loop.signing.timestamp <= MAX_TIMESTAMP
    # The all-zero key with timestamp 0 turns it off.
    assert _feed(loop, secure, M.MAVLink_setup_signing_message(1, 1, [0] * 32, 0).pack(plain)) == 1
    assert not loop.signing.enabled
    assert _feed(loop, insecure, M.MAVLink_param_set_message(1, 1, b"LQR_Q_V", 220.0, 9).pack(plain)) == 1
    assert loop.faults.as_dict().keys() <= {"signing: unsigned", "signing: bad signature"}


def test_hostile_setup_signing_from_an_ordinary_link_never_sets_a_key(tmp_path, trims):
    """The fuzz's SETUP_SIGNING frames on a vehicle without a key: nothing is set, nothing raises."""
    from autopilot.loop import AutopilotLoop
    from autopilot.mission import MissionStore
    from autopilot.params import ParamStore
    from autopilot.vehicle import Vehicle

    vehicle = Vehicle(trims.airframe, ParamStore(tmp_path / "p.json"), MissionStore(tmp_path / "m.json"))
    signing = Signing(tmp_path / SIGNING_FILE)
    link = open_link("udpin:127.0.0.1:0", signing=signing)
    loop = AutopilotLoop(vehicle, [link], "udpout:127.0.0.1:9", signing=signing)
    try:
        hostile = HostileGcs(seed=2)
        for _ in range(1000):
            _feed(loop, link, hostile.frame("SETUP_SIGNING"))
        assert signing.key is None and loop.faults.as_dict() == {}
        assert not (tmp_path / SIGNING_FILE).exists()
    finally:
        loop.close()


def test_a_secure_link_must_be_on_loopback():
    with pytest.raises(LinkError, match="loopback"):
        open_link("udpin:0.0.0.0:0", secure=True)
    with pytest.raises(LinkError, match="loopback"):
        open_link("udpout:10.1.2.3:14550", secure=True)
    open_link("udpin:127.0.0.1:0", secure=True).close()


def test_the_telemetry_log_keeps_no_signature_and_no_key(tmp_path):
    import io

    from autopilot.gcs.links import TelemetryLog

    s = Signing(None)
    s.set_key(KEY)
    buf = io.BytesIO()
    link = open_link("udpin:127.0.0.1:0", TelemetryLog(buf), signing=s, secure=True)
    try:
        link.send(link.pack(M.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3)))
        holder = SignedGcs(KEY, seed=11)
        link.parse(holder.signed(M.MAVLink_param_set_message(1, 1, b"LQR_Q_V", 250.0, 9)))
        link.parse(M.MAVLink_setup_signing_message(1, 1, list(OTHER), 5).pack(M.MAVLink(None, 255, 190)))
    finally:
        link.close()
    data = buf.getvalue()
    assert OTHER not in data and KEY not in data
    frames = []
    reader = new_mavlink(255, 190)
    i = 0
    while i < len(data):  # '>Q' stamp, then one frame
        frame_len = 12 + data[i + 9]
        frames.append(data[i + 8 : i + 8 + frame_len])
        i += 8 + frame_len
    kinds = [parse_datagram(reader, f)[0].get_type() for f in frames]
    assert kinds == ["HEARTBEAT", "PARAM_SET"], "SETUP_SIGNING is never logged"
    assert not any(f[2] & M.MAVLINK_IFLAG_SIGNED for f in frames)


def test_a_flood_of_setup_signing_gets_one_answer_per_second(signed_loop):
    loop = signed_loop
    holder = SignedGcs(KEY, seed=12)
    before = sum("SETUP_SIGNING refused" in t for t in loop.texts)
    for _ in range(500):
        _feed(loop, loop.links[0], holder.signed(M.MAVLink_setup_signing_message(1, 1, list(OTHER), 0)))
    assert sum("SETUP_SIGNING refused" in t for t in loop.texts) - before <= 1
    assert loop.signing.key == KEY
