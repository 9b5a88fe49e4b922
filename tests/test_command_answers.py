"""A request's answer is its own: a COMMAND_ACK owed to a re-sent copy of an earlier call is not taken for
the answer of the next call with the same command id, nor a PARAM_VALUE owed to a re-sent read (or
parameter list) for the echo of the next PARAM_SET of that parameter, nor a MISSION_ACK owed to a re-sent
MISSION_CLEAR_ALL for the answer to the next clear, nor a MISSION_COUNT owed to a re-sent download for the
count of the next; and a clear the vehicle refused is reported refused.

The vehicle here is a scripted peer on a loopback socket, so what it answers, and in which order, does not
depend on the machine's speed: it holds its answer to an ``arm``'s first copy until the client has re-sent
it (as a slow or loaded vehicle's late answer makes the client do), then answers both copies, the second
one only when the next frame of the client arrives, so that the stale ACCEPTED reaches the client after its
next request went out. The next command is a disarm in flight, which the vehicle refuses. The parameter
cases go the same way: a read (or list) re-sent, its second answer (the old value) late, then a set the
vehicle accepts.
"""

from __future__ import annotations

import random
import socket
import threading

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs_tools.client.gcs_client import GcsClient, GcsFailed, GcsRefused

ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
PARAM = "LQR_Q_V"
RESEND_AFTER_S = 0.3  # the client's timeout per copy: the scripted vehicle waits for the re-send anyway


class ScriptedVehicle(threading.Thread):
    """System 1 on a loopback socket: one heartbeat, then answers as ``timesync`` and ``stale`` say.

    ``stale``: "late" sends the answer to the arm's second copy when the client's next frame (after the
    re-send) arrives, ahead of answering it; "lost" never sends it. ``timesync``: answer TIMESYNC requests.
    ``hostile``: ahead of every answer, junk bytes and frames the client must not take for one (another
    command's ACK, another parameter's value, a TIMESYNC request, an echo of another ts1, noise)."""

    def __init__(self, client_port: int, stale: str = "late", timesync: bool = True, hostile: bool = False):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.dest = ("127.0.0.1", client_port)
        self.mav = M.MAVLink(None, 1, 1)
        self.parser = M.MAVLink(None, 1, 1)
        self.parser.robust_parsing = True
        self.stale, self.timesync = stale, timesync
        self.arm_copies: list = []
        self.param_requests: list = []  # PARAM_REQUEST_READ and _LIST, as they came
        self.value = 200.0
        self.clears = 0
        self.lists = 0
        self.mission_count = 2  # items the vehicle says it holds (none are asked for in these tests)
        self.refuse_clear_from = 99  # the clears from this one on are refused (the store failed)
        self.owed = None  # the ACK of the arm's second copy, not sent yet
        self.timesyncs = 0
        self.done = threading.Event()
        self.hostile = random.Random(7) if hostile else None

    def send(self, msg) -> None:
        if self.hostile is not None:
            self._junk(self.hostile)
        self.sock.sendto(msg.pack(self.mav), self.dest)

    def _junk(self, rng: random.Random) -> None:
        frames = [
            M.MAVLink_command_ack_message(ARM + 1, M.MAV_RESULT_FAILED, 0, 0, 255, 190),
            M.MAVLink_command_ack_message(65535, 255, 255, -1, 0, 0),
            M.MAVLink_param_value_message(b"NO_SUCH_PARAM", float("nan"), 255, 65535, 65535),
            M.MAVLink_param_value_message(b"\xff\xfe" * 8, 1.0, M.MAV_PARAM_TYPE_REAL32, 0, 1),
            M.MAVLink_timesync_message(0, 99),  # a request, not an answer
            M.MAVLink_timesync_message(5, -1),  # an answer to nobody
        ]
        for f in frames:
            self.sock.sendto(f.pack(self.mav), self.dest)
        # noise with frame starts in it, then a frame cut short: the datagram right behind, the answer, must
        # still be read whole (the client parses each datagram from a clean parser)
        self.sock.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), self.dest)
        whole = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, 0, 0, 3, 3).pack(self.mav)
        self.sock.sendto(whole[: rng.randrange(1, len(whole))], self.dest)

    def ack(self, command: int, result: int):
        return M.MAVLink_command_ack_message(command, result, 0, 0, 255, 190)

    @staticmethod
    def mission_ack(msg):
        return M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_ACCEPTED, msg.mission_type)

    def param_value(self):
        return M.MAVLink_param_value_message(PARAM.encode(), self.value, M.MAV_PARAM_TYPE_REAL32, 1, 0)

    def run(self) -> None:
        self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, 0, 0, 3, 3))
        while not self.done.is_set():
            try:
                data = self.sock.recv(2048)
            except TimeoutError:
                continue
            for msg in self.parser.parse_buffer(data) or []:
                self.handle(msg)

    def handle(self, msg) -> None:
        kind = msg.get_type()
        if kind not in (
            "COMMAND_LONG",
            "TIMESYNC",
            "PARAM_REQUEST_READ",
            "PARAM_REQUEST_LIST",
            "PARAM_SET",
            "MISSION_CLEAR_ALL",
            "MISSION_REQUEST_LIST",
        ):
            return  # the client's heartbeats
        if self.owed is not None:
            if self.stale == "late":
                self.send(self.owed)  # answered in turn: the copy reached the vehicle before this frame
            self.owed = None
        if kind == "TIMESYNC":
            self.timesyncs += 1
            if self.timesync and msg.tc1 == 0:
                self.send(M.MAVLink_timesync_message(123456789, msg.ts1))
        elif kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"):
            self.param_requests.append(kind)
            if len(self.param_requests) == 2:  # the first request re-sent: both answered, the second later
                self.owed = self.param_value()  # before the answer: the client may go on at once
                self.send(self.param_value())
            elif len(self.param_requests) > 2:
                self.send(self.param_value())
        elif kind == "MISSION_REQUEST_LIST":
            self.lists += 1
            count = M.MAVLink_mission_count_message(255, 190, self.mission_count, msg.mission_type)
            if self.lists == 2:  # the first re-sent: both answered, the second later
                self.owed = count  # before the answer: the client may go on at once
                self.send(count)
            elif self.lists > 2:
                self.send(count)
        elif kind == "MISSION_CLEAR_ALL":
            self.clears += 1
            if self.clears >= self.refuse_clear_from:
                text = "Mission not saved (No space left on device): mission unchanged"
                self.send(M.MAVLink_statustext_message(M.MAV_SEVERITY_ERROR, text.encode()))
                self.send(M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_ERROR, msg.mission_type))
            elif self.clears == 2:  # the first re-sent: both answered, the second later
                self.owed = self.mission_ack(msg)  # before the answer: the client may go on at once
                self.send(self.mission_ack(msg))
        elif kind == "PARAM_SET":
            self.value = msg.param_value
            self.send(self.param_value())  # the echo: accepted
        elif msg.command == ARM and msg.param1 == 1.0:
            self.arm_copies.append(msg)
            if len(self.arm_copies) == 2:  # the re-send: both copies answered, the second one later
                self.owed = self.ack(ARM, M.MAV_RESULT_ACCEPTED)  # before the answer: the client may go on
                self.send(self.ack(ARM, M.MAV_RESULT_ACCEPTED))
        elif msg.command == ARM:
            self.send(self.ack(ARM, M.MAV_RESULT_DENIED))  # disarm in flight


@pytest.fixture
def scripted():
    made = []

    def start(**kw):
        g = GcsClient("udpin:127.0.0.1:0")
        v = ScriptedVehicle(g.local_port, **kw)
        v.start()
        made.append((g, v))
        g.wait_heartbeat(5.0)
        return g, v

    yield start
    for g, v in made:
        v.done.set()
        v.join(5.0)
        v.sock.close()
        g.close()


@pytest.mark.parametrize(
    ("stale", "timesync", "hostile"),
    [
        ("late", True, False),
        ("lost", True, False),
        ("late", False, False),
        ("lost", False, False),
        ("late", True, True),
    ],
)
def test_the_late_answer_to_a_re_sent_arm_is_not_the_answer_to_the_disarm_after_it(scripted, stale, timesync, hostile):
    g, v = scripted(stale=stale, timesync=timesync, hostile=hostile)
    assert g.command(ARM, 1, 0, timeout_s=RESEND_AFTER_S) == M.MAV_RESULT_ACCEPTED
    assert len(v.arm_copies) == 2 and [c.confirmation for c in v.arm_copies] == [0, 1]
    assert g.command(ARM, 0, 0, timeout_s=RESEND_AFTER_S) == M.MAV_RESULT_DENIED
    assert v.timesyncs == 1  # one fence, ahead of the disarm
    assert g.stale_answers == (1 if stale == "late" else 0)


def test_a_command_answered_at_once_sends_no_fence(scripted):
    g, v = scripted()
    assert g.command(ARM, 0, 0, timeout_s=RESEND_AFTER_S) == M.MAV_RESULT_DENIED
    assert g.command(ARM, 0, 0, timeout_s=RESEND_AFTER_S) == M.MAV_RESULT_DENIED
    assert v.timesyncs == 0 and g.stale_answers == 0


@pytest.mark.parametrize(("ask", "hostile"), [("read", False), ("list", False), ("read", True)])
def test_the_late_answer_to_a_re_sent_parameter_request_is_not_the_echo_of_the_set_after_it(scripted, ask, hostile):
    g, v = scripted(hostile=hostile)
    if ask == "read":
        assert g.param_get(PARAM).value == 200.0
    else:
        assert set(g.param_list()) == {PARAM}
    assert len(v.param_requests) == 2 and v.owed is not None
    assert g.param_set(PARAM, 210.0).value == 210.0  # the vehicle's echo, not the old value still owed
    assert v.timesyncs == 1 and g.stale_answers == 1


def test_a_clear_the_vehicle_refused_is_reported_refused_with_its_reason(scripted):
    g, v = scripted()
    v.refuse_clear_from = 1
    with pytest.raises(GcsRefused, match=r"mission clear refused: MAV_MISSION_ERROR \(Mission not saved"):
        g.mission_clear()


def test_the_late_answer_to_a_re_sent_clear_is_not_the_answer_to_the_clear_after_it(scripted):
    g, v = scripted()
    v.refuse_clear_from = 3  # the next clear, after the two copies of the first
    g.mission_clear()
    assert v.clears == 2 and v.owed is not None
    with pytest.raises(GcsRefused, match="mission clear refused"):
        g.mission_clear()
    assert v.timesyncs == 1 and g.stale_answers == 1


def test_the_late_count_of_a_re_sent_download_is_not_the_count_of_the_download_after_it(scripted):
    g, v = scripted()
    v.mission_count = 0
    assert g.mission_download() == []
    assert v.lists == 2 and v.owed is not None  # owed: the count 0, from before the upload below
    v.mission_count = 1  # a mission uploaded meanwhile (by another ground station)
    with pytest.raises(GcsFailed, match="timed out at item 0"):  # this vehicle holds no items to give
        g.mission_download(timeout_s=1.0)
    assert v.timesyncs == 1 and g.stale_answers == 1


def test_status_shows_the_mode_of_the_newest_heartbeat_beside_the_telemetry_it_read(capsys):
    """``status`` waits for fresh telemetry after it connects; the mode it prints beside it is the newest
    heartbeat's, not the one it connected on (the vehicle changed mode in between)."""
    import json

    from gcs_tools.cli import main
    from morph_core.gcs_wire import MODES

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    mav = M.MAVLink(None, 1, 1)

    def vehicle():
        try:
            _, client = sock.recvfrom(2048)  # the client's first frame: its heartbeat
        except TimeoutError:
            return
        armed = M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        for msg in (
            M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, armed, MODES["MANUAL"], 4, 3),
            M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, armed, MODES["AUTO"], 4, 3),
            M.MAVLink_vfr_hud_message(40.0, 40.0, 0, 50, 5000.0, 0.0),
            M.MAVLink_attitude_message(1000, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0),
            M.MAVLink_servo_output_raw_message(0, 0, 1500, 1500, 1500, 1500, 1200, 0, 0, 0),
        ):
            sock.sendto(msg.pack(mav), client)

    t = threading.Thread(target=vehicle, daemon=True)
    t.start()
    try:
        code = main(["--connect", f"udpout:127.0.0.1:{sock.getsockname()[1]}", "--timeout", "3", "status", "--json"])
    finally:
        t.join(5.0)
        sock.close()
    assert code == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["mode"] == "AUTO" and doc["airspeed_m_s"] == 40.0, doc
