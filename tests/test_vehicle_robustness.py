"""Failsafes, hostile input and a lossy link: the vehicle keeps flying and answering."""

import random
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs_tools.client.gcs_client import GcsClient
from gcs_tools.sitl.launch import AutopilotProcess, PlantProcess
from morph_core.mission_item import MissionItem

pytestmark = pytest.mark.process

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")


def small_mission():
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
        MissionItem(1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, z=20.0),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=600.0),
    ]


def flying(g, timeout_s=3.0):
    """Airspeed and altitude from VFR_HUD, after the stream has moved on."""
    hud = g.recv("VFR_HUD", timeout_s)
    return (hud.airspeed, hud.alt) if hud else None


def test_plant_silent_failsafe_and_recovery(sitl):
    s = sitl(plant_args=TRIMMED)
    g = s.client
    g.arm()
    assert g.wait_statustext("Armed", 3.0)
    port = s.plant.port
    s.plant.stop()
    assert g.wait_statustext("Plant silent", 5.0)
    st = g.recv("SYS_STATUS", 3.0)
    assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    hb = g.recv("HEARTBEAT", 3.0)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    s.stack.plant = PlantProcess(*TRIMMED, sim=f"udpin:127.0.0.1:{port}")  # stopped with the rest
    assert g.wait_statustext("back", 5.0)
    st = g.recv("SYS_STATUS", 3.0, cond=lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_3D_GYRO)
    assert st is not None
    assert abs(flying(g)[0] - 40.0) < 2.0


def test_gcs_lost_triggers_rtl(sitl):
    s = sitl(plant_args=TRIMMED)
    g = s.client
    g.param_set("FS_GCS_ENABL", 1)  # off by default, as in ArduPlane
    g.param_set("FS_GCS_TIMEOUT", 1.0)
    g.set_mode("GUIDED")
    g.arm()
    g.recv("NO_SUCH_MESSAGE", 1.5)  # let heartbeats flow, so the vehicle knows a GCS
    # fall silent: read the vehicle's messages without sending heartbeats
    g._next_heartbeat = float("inf")
    hb = g.recv("HEARTBEAT", 6.0, cond=lambda m: m.custom_mode == 11)
    assert hb is not None, "no RTL after the GCS went silent"
    g._next_heartbeat = 0.0
    assert g.wait_statustext("GCS link back", 5.0)


def test_gcs_lost_with_the_failsafe_off_changes_nothing(sitl):
    """The default: a ground station that goes away (a one-shot command) leaves the flight alone."""
    s = sitl(plant_args=TRIMMED)
    g = s.client
    assert g.param_get("FS_GCS_ENABL").value == 0
    g.param_set("FS_GCS_TIMEOUT", 1.0)
    g.set_mode("GUIDED")
    g.arm()
    g.recv("NO_SUCH_MESSAGE", 1.5)
    g._next_heartbeat = float("inf")
    g.recv("NO_SUCH_MESSAGE", 3.0)  # three timeouts of silence
    assert not any("GCS link lost" in t for t in g.statustexts), g.statustexts
    hb = g.recv("HEARTBEAT", 2.0)
    assert hb.custom_mode == 15 and hb.system_status == M.MAV_STATE_ACTIVE


def test_disarm_in_flight_needs_force(sitl):
    from gcs_tools.client.gcs_client import GcsError

    s = sitl(plant_args=TRIMMED)
    g = s.client
    g.arm()
    with pytest.raises(GcsError, match="disarm refused: the vehicle is flying; give --force"):
        g.disarm()
    g.disarm(force=True)
    assert not g.recv("HEARTBEAT", 2.0).base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_hostile_bytes_leave_vehicle_flying_params_and_mission_intact(sitl):
    s = sitl(plant_args=TRIMMED)
    g = s.client
    g.mission_upload(small_mission())
    g.param_set("LQR_Q_V", 210.0)
    g.set_mode("GUIDED")
    g.arm()
    rng = random.Random(5)
    mav = M.MAVLink(None, 255, 190)
    good = mav.param_set_encode(1, 1, b"LQR_Q_V", 999.0, M.MAV_PARAM_TYPE_REAL32).pack(mav)
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 0x55
    attacks = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280))) for _ in range(200)]
    attacks += [good[:n] for n in range(1, len(good))]
    attacks += [bytes(bad_crc)] * 5
    attacks += [
        mav.mission_item_int_encode(1, 1, 7, 3, 16, 0, 1, 0, 0, 0, 0, 0, 0, float("nan"), 0).pack(mav),
        mav.param_request_read_encode(1, 1, b"", 30000).pack(mav),
        mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9).pack(mav),
        mav.param_set_encode(1, 1, b"LQR_Q_V", float("inf"), 9).pack(mav),
        mav.command_long_encode(1, 1, 400, 0, float("nan"), *[float("nan")] * 6).pack(mav),
        mav.set_mode_encode(1, 1, 99).pack(mav),
        mav.file_transfer_protocol_encode(0, 1, 1, [0] * 251).pack(mav),
    ]
    # A blocking socket: a burst from a non-blocking one can fail with EAGAIN at the sender
    # (loopback charges queued datagrams to it), which would test nothing.
    (vehicle_addr,) = g.conn.clients
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        for junk in attacks + [b"".join(attacks[:50])]:
            raw.sendto(junk, vehicle_addr)
            time.sleep(0.0005)  # a hostile peer, not a flood: the receive buffer is not under test
    # MISSION_COUNT.count is a uint16: 65535 is the most absurd count the wire can carry. Sent by the ground
    # station in its own frame order: a frame numbered before its upload's would be dropped as stale.
    for count in (65535, 50000):
        g.mav.mission_count_send(1, 1, count, 0)
        nack = g.recv("MISSION_ACK", 5.0, cond=lambda m: m.type == M.MAV_MISSION_NO_SPACE)
        assert nack is not None, f"no NO_SPACE answer to MISSION_COUNT {count}"
    assert g.param_get("LQR_Q_V").value == 210.0
    time.sleep(3.0)  # any half-started upload times out; the stored mission must be untouched
    assert g.mission_download() == small_mission()
    hb = g.recv("HEARTBEAT", 2.0)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 15
    V, alt = flying(g)
    assert abs(V - 40.0) < 1.5 and abs(alt - 5000.0) < 10.0
    assert s.autopilot.alive() and s.plant.alive()


class LossyProxy:
    """UDP proxy between the vehicle's udpout and a GCS, dropping a fraction of packets each way."""

    def __init__(self, drop: float, seed: int = 1):
        self.drop = drop
        self.rng = random.Random(seed)
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", 0))
        self.gcs_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs_side.bind(("127.0.0.1", 0))
        self.gcs_addr = None
        self.vehicle_addr = None
        self.dropped = self.passed = 0
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def vehicle_port(self):
        return self.vehicle_side.getsockname()[1]

    @property
    def gcs_port(self):
        return self.gcs_side.getsockname()[1]

    def _run(self):
        import select

        while not self._stop:
            r, _, _ = select.select([self.vehicle_side, self.gcs_side], [], [], 0.1)
            for sock in r:
                data, addr = sock.recvfrom(65535)
                if sock is self.vehicle_side:
                    self.vehicle_addr, dest, out = addr, self.gcs_addr, self.gcs_side
                else:
                    self.gcs_addr, dest, out = addr, self.vehicle_addr, self.vehicle_side
                if dest is None:
                    continue
                if self.rng.random() < self.drop:
                    self.dropped += 1
                    continue
                self.passed += 1
                out.sendto(data, dest)

    def close(self):
        self._stop = True
        self.thread.join(2)
        self.vehicle_side.close()
        self.gcs_side.close()


@pytest.mark.slow
def test_lossy_link_mission_upload_completes_and_flight_goes_on(tmp_path):
    proxy = LossyProxy(0.2)
    plant = PlantProcess(*TRIMMED)
    try:
        with (
            AutopilotProcess(
                plant.port, tmp_path, "--no-default-gcs", "--gcs", f"udpout:127.0.0.1:{proxy.vehicle_port}"
            ) as ap,
            GcsClient(f"udpout:127.0.0.1:{proxy.gcs_port}") as g,
        ):
            g.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            g.wait_heartbeat(10.0)
            # 20 % lost each way: a request and its answer get through 64 % of the time, so 4 copies fail 1.7 %
            # of calls and 11 copies 1e-5 (the mission protocol's own retries are the test)
            g.set_mode("GUIDED", retries=10)
            g.arm(retries=10)
            items = small_mission() + [
                MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=float(i)) for i in range(7)
            ]
            items = [it.renumbered(i) for i, it in enumerate(items)]
            g.mission_upload(items, timeout_s=60.0)
            assert g.mission_download(timeout_s=60.0) == items
            V, alt = flying(g, 5.0)
            assert abs(V - 40.0) < 1.5 and abs(alt - 5000.0) < 10.0
            assert ap.alive()
        assert proxy.dropped > 10
    finally:
        plant.stop()
        proxy.close()
