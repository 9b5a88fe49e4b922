"""Signing between live processes: pymavlink clients with, without and with another key, and MAVProxy's
``signing setup`` over a secure link, then a mission flown by MAVProxy holding the key."""

from __future__ import annotations

import json
import re
import socket
import time

import pytest
from conftest import PATIENCE_S
from pymavlink.dialects.v20 import ardupilotmega as M
from test_third_party_gcs import TRIMMED, mavproxy, mission, wait_heartbeat, wait_reached  # noqa: F401 (a fixture)

from gcs_tools.client.gcs_client import GcsClient, GcsError
from gcs_tools.client.missionfile import save_mission
from morph_core.signing import key_from_passphrase, key_id, signature_ok, write_key_file

pytestmark = pytest.mark.process

KEY = bytes(range(7, 39))
OTHER = bytes(range(70, 102))
GUIDED, AUTO = 15, 10


def _recorded(g: GcsClient) -> list[bytes]:
    """Every frame ``g`` sends from now on, as it went out."""
    sent: list[bytes] = []
    write = g.conn.write

    def record(buf):
        sent.append(bytes(buf))
        return write(buf)

    g.conn.write = record
    return sent


def _vehicle_address(g: GcsClient):
    (address,) = g.conn.clients  # a udpin connection's peers: the vehicle's udpout socket
    return address


def test_signed_commands_work_unsigned_wrong_key_and_replayed_ones_do_nothing(sitl, tmp_path):
    key_file = tmp_path / "fleet.key"
    write_key_file(key_file, KEY)
    with (
        GcsClient("udpin:127.0.0.1:0", signing_key=KEY) as owner,
        GcsClient("udpin:127.0.0.1:0", signing_key=OTHER) as impostor,
    ):
        stats = tmp_path / "stats.json"
        s = sitl(
            "--signing-key",
            str(key_file),
            "--gcs",
            f"udpout:127.0.0.1:{owner.local_port}",
            "--gcs",
            f"udpout:127.0.0.1:{impostor.local_port}",
            "--stats-json",
            str(stats),
            plant_args=TRIMMED,
        )
        keyless = s.client  # the fixture's client has no key: it reads telemetry only
        hb = owner.wait_heartbeat(5.0)
        assert signature_ok(KEY, hb.get_msgbuf()), "the vehicle's frames are signed with the key"
        assert keyless.recv("HEARTBEAT", 3.0) is not None, "telemetry stays readable without the key"
        with pytest.raises(GcsError, match="its frames are signed with another key than --signing-key gives"):
            impostor.wait_heartbeat(2.0)

        # The key holder commands the vehicle.
        captured = _recorded(owner)
        assert owner.param_set("LQR_Q_H", 300.0).value == 300.0
        owner.set_mode("GUIDED")
        owner.arm()
        assert wait_heartbeat(owner, GUIDED, armed=True) is not None
        owner.set_mode("LOITER")
        assert owner.param_set("LQR_Q_H", 333.0).value == 333.0

        # Keyless, wrong-key and replayed frames: sent, and nothing happens.
        for g in (keyless, impostor):
            g.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
            g.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
            g.mav.param_set_send(1, 1, b"ARMING_CHECK", 0.0, M.MAV_PARAM_TYPE_INT32)
            g.mav.param_set_send(1, 1, b"LQR_Q_V", 321.0, M.MAV_PARAM_TYPE_REAL32)
            g.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
        replays = list(captured)
        assert replays, "the owner's frames were recorded"
        address = _vehicle_address(keyless)
        for frame in replays:  # the owner's own frames, again, from the keyless client's socket
            keyless.conn.port.sendto(frame, address)
        time.sleep(1.0)
        assert owner.param_get("LQR_Q_H").value == 333.0, "a replayed PARAM_SET rolled a parameter back"
        assert owner.param_get("LQR_Q_V").value == 200.0
        assert owner.param_get("ARMING_CHECK").value == 1.0
        hb = wait_heartbeat(owner, 12, armed=True)
        assert hb is not None, "a refused frame disarmed the vehicle or changed its mode"
        assert owner.wait_statustext("unsigned", 3.0) and owner.wait_statustext("bad signature", 3.0)
        assert owner.wait_statustext("replayed", 3.0)
        s.autopilot.stop()
    counts = json.loads(stats.read_text())["signing"]["counts"]
    assert counts["unsigned"] >= 5 and counts["bad signature"] >= 5 and counts["replayed"] == len(replays)


def test_morph_gcs_signing_setup_over_the_secure_link_then_signed_commands(sitl, tmp_path, capsys):
    from gcs_tools.cli import main

    s = sitl("--secure-gcs", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0", plant_args=TRIMMED)
    secure_port, ordinary_port = s.autopilot.listening_port(1), s.autopilot.listening_port(0)
    key_file = tmp_path / "gcs.key"
    # Over an ordinary link the vehicle refuses the key.
    assert (
        main(
            [
                "signing",
                "setup",
                "--signing-key",
                str(key_file),
                "--connect",
                f"udpout:127.0.0.1:{ordinary_port}",
                "--timeout",
                "4",
            ]
        )
        == 2
    )
    assert "SETUP_SIGNING refused: not a secure link" in capsys.readouterr().err
    assert (
        main(["signing", "setup", "--signing-key", str(key_file), "--connect", f"udpout:127.0.0.1:{secure_port}"]) == 0
    )
    out = capsys.readouterr().out
    assert re.search(r"vehicle: signs with key [0-9a-f]{8}", out)
    ordinary = f"udpout:127.0.0.1:{ordinary_port}"
    assert main(["--connect", ordinary, "--signing-key", str(key_file), "params", "set", "LQR_Q_V", "250"]) == 0
    assert main(["--connect", ordinary, "--timeout", "3", "params", "set", "LQR_Q_V", "260"]) == 2
    capsys.readouterr()
    assert main(["--connect", ordinary, "signing", "status", "--signing-key", str(key_file)]) == 0
    assert "signed with this key" in capsys.readouterr().out
    assert main(["--connect", ordinary, "--signing-key", str(key_file), "params", "get", "LQR_Q_V"]) == 0
    assert "250" in capsys.readouterr().out
    # Turned off on purpose, over the secure link.
    assert main(["--connect", f"udpout:127.0.0.1:{secure_port}", "signing", "remove"]) == 0
    assert main(["--connect", ordinary, "params", "set", "LQR_Q_V", "270"]) == 0


@pytest.mark.slow
@pytest.mark.timeout(4 * PATIENCE_S)
def test_mavproxy_signing_setup_then_mavproxy_with_the_key_flies_a_mission(sitl, mavproxy, tmp_path):
    # No GCS failsafe: between the ground stations below no admitted heartbeat comes for longer than its 5 s.
    s = sitl(
        "--secure-gcs",
        "udpin:127.0.0.1:0",
        "--gcs",
        "udpin:127.0.0.1:0",
        "--gcs",
        "udpin:127.0.0.1:0",
        "--param",
        "FS_GCS_ENABL=0",
        plant_args=TRIMMED,
    )
    g = s.client
    # not read while the MAVProxy instances run: a buffer that holds it all (the kernel drops the rest)
    g.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    pos = g.recv("GLOBAL_POSITION_INT", PATIENCE_S)
    ordinary, keyless_port, secure = (s.autopilot.listening_port(i) for i in range(3))
    passphrase = "fly-the-morphing-wing"  # MAVProxy takes one word
    key = key_from_passphrase(passphrase)

    # MAVProxy on an ordinary link: its signing setup is refused, and the vehicle stays unsigned.
    mp = mavproxy(ordinary)
    mp.expect(r"Detected vehicle 1:1")
    mark = mp.send(f"signing setup {passphrase}")
    mp.expect(r"SETUP_SIGNING refused: not a secure link", mark)
    mp.close()

    # MAVProxy on the secure link sets the key on both ends.
    mp = mavproxy(secure)
    mp.expect(r"Detected vehicle 1:1")
    mark = mp.send(f"signing setup {passphrase}")
    mp.expect(rf"signing on, key {key_id(key)}", mark)
    mp.close()
    signed = lambda m: len(m.get_msgbuf()) > 25 and signature_ok(key, m.get_msgbuf())
    assert g.recv("HEARTBEAT", PATIENCE_S, cond=signed) is not None, "the vehicle does not sign with MAVProxy's key"

    # Without the key: MAVProxy cannot arm the vehicle.
    thief = mavproxy(keyless_port)
    thief.expect(r"Detected vehicle 1:1")
    thief.send("mode GUIDED")
    thief.send("arm throttle")
    time.sleep(2.0)
    assert "ACCEPTED" not in thief.output
    assert wait_heartbeat(g, 12, armed=False) is not None
    thief.close()

    # With the key (`signing key`, as an operator's second ground station would): a mission.
    mp = mavproxy(ordinary)
    mp.expect(r"Detected vehicle 1:1")
    mark = mp.send(f"signing key {passphrase}")
    mp.expect(r"Setup signing key", mark)
    items = mission(pos, climb_m=40.0, speed_m_s=45.0, loiter_s=10.0, home_frame=M.MAV_FRAME_GLOBAL)
    path = save_mission(items, tmp_path / "climb.waypoints")
    mark = mp.send(f"wp load {path}")
    mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", mark)
    mark = mp.send("mode AUTO")
    mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", mark)
    mark = mp.send("arm throttle")
    mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", mark)
    assert wait_heartbeat(g, AUTO, armed=True) is not None
    assert wait_reached(g, [1, 2, 3]) == {1, 2, 3}, (g.statustexts, mp.output[-3000:])
    mp.expect(r"AP: Mission complete", mark)
