"""The plant as a process behind its sim link, driven over loopback UDP."""

import json
import math
import random
import select
import socket
import time

import numpy as np
import pytest
from conftest import PATIENCE_S
from pymavlink import mavutil

from gcs_tools.sitl.simclient import SimClient
from morph_core.errors import SimLinkError
from morph_core.simlink import ActuatorCommand, encode_command, new_mavlink
from sitl_plant import data_path
from sitl_plant.recorder import load_truth_log

pytestmark = pytest.mark.process

TRIM = ActuatorCommand(-0.28904, 42.619, 0.2)
NOISE_CONFIG = data_path("noise_paper.toml")  # seeded sensor and actuator noise: every row its own


def test_pymavlink_script_gets_one_state_per_command(plant_process):
    """A command answers a state by carrying its time_usec; each such command is one step."""
    plant = plant_process()
    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{plant.port}", source_system=1, source_component=1, dialect="ardupilotmega"
    )
    try:
        times = []
        controls = [-0.41, 0.43, 0.2] + [0.0] * 13
        t = 0
        for _ in range(50):
            conn.mav.hil_actuator_controls_send(t, controls, 128, 1)
            msg = conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=PATIENCE_S)
            assert msg is not None
            t = msg.time_usec
            times.append(t)
        # no extra state arrives without a command
        assert conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.3) is None
        # a duplicate (or a re-send after a lost step) gets the current state back, never a second step
        for stale in (t - 10_000, 0, t + 10_000):
            conn.mav.hil_actuator_controls_send(stale, controls, 128, 1)
            msg = conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=PATIENCE_S)
            assert msg is not None and msg.time_usec == t
    finally:
        conn.close()
    assert times == [10_000 * (i + 1) for i in range(50)]


def test_plant_serves_the_first_autopilot_and_ignores_others(plant_process):
    """Once commanded, the plant is pinned to that peer: another socket can neither step it nor steal its steps."""
    plant = plant_process()
    with (
        SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as pilot,
        SimClient.from_endpoint(plant.endpoint) as intruder,
    ):
        pilot.hello()
        s = pilot.step(TRIM)
        intruder.timeout_s = 0.3
        intruder.send(intruder.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(intruder.mav))
        intruder.send(
            encode_command(intruder.mav, s.time_us, ActuatorCommand(0.7, 100.0, 1.0), armed=True, lockstep=True)
        )
        with pytest.raises(SimLinkError):
            intruder.receive_step()  # nothing comes back to it
        s2 = pilot.step(TRIM)
        assert s2.time_us == s.time_us + 10_000  # the intruder's command did not step the plant
        assert s2.actuators.elevator_rad == pytest.approx(TRIM.elevator_rad, abs=1e-3)
        assert any("ignoring sim-link traffic" in t for t in pilot.statustexts)


def test_hello_returns_initial_state_without_stepping(plant_process):
    plant = plant_process()
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        s = c.hello()
        assert s.time_us == 0
        assert s.state == pytest.approx((35.0, 0.1968, 0.1729, 0.0, 4990.0), abs=1e-3)
        assert c.step(TRIM).time_us == 10_000


def _stream(plant_process, tmp_path, seed):
    cfg = tmp_path / "noise.toml"
    cfg.write_text(
        '[actuator_noise]\nelevator_rad = { value = 0.02, unit = "rad", source = "test" }\n'
        '[sensor_noise]\nalpha_rad = { value = 0.002, unit = "rad", source = "test" }\n'
    )
    plant = plant_process("--seed", str(seed), "--config", str(cfg))
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        return [c.step(TRIM) for _ in range(300)]


def test_same_seed_gives_identical_state_streams(plant_process, tmp_path):
    a = _stream(plant_process, tmp_path, 3)
    b = _stream(plant_process, tmp_path, 3)
    c = _stream(plant_process, tmp_path, 4)
    assert a == b
    assert a != c


def test_realtime_speedup_10(plant_process):
    plant = plant_process("--speedup", "10")
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        first = c.step(TRIM)
        wall0 = time.monotonic()
        s = first
        while s.time_us - first.time_us < 10_000_000:
            s = c.receive_step()
        wall = time.monotonic() - wall0
    # the pacing never runs ahead of 10x (a loaded machine can only make it slower, so the upper
    # bound only ends a hang); how close to 10x it keeps on a quiet machine is a benchmark's question
    assert 0.85 < wall < PATIENCE_S, f"10 simulated seconds took {wall:.2f} s at speedup 10"


def test_garbage_and_nan_leave_the_plant_stepping(plant_process, tmp_path):
    stats = tmp_path / "stats.json"
    plant = plant_process("--stats-json", str(stats))
    rng = random.Random(1)
    mav = new_mavlink(1, 1)
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        good = encode_command(mav, 0, TRIM, armed=True, lockstep=True)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        attacks = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(30)]
        attacks += [good[:n] for n in (1, 5, 11, 20)]  # truncated frames
        attacks += [bytes(bad_crc), b"\xfd" * 400, b"", b"\xfe\xff" + bytes(300)]
        attacks += [mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)]  # unknown here
        for junk in attacks:
            c.send(junk)
        # commands with NaN and absurd values are held / clamped, still one step each
        for cmd in (
            ActuatorCommand(math.nan, math.nan, math.nan),
            ActuatorCommand(math.inf, -1e30, 5.0),
            ActuatorCommand(-0.1, 1e9, -3.0),
        ):
            s = c.step(cmd)
            assert all(math.isfinite(v) for v in s.state)
        t = s.time_us
        assert c.step(TRIM).time_us == t + 10_000
        assert any("plant:" in text for text in c.statustexts)
    assert plant.alive()
    code, err = plant.stop()
    assert code == 0
    faults = json.loads(stats.read_text())["faults"]
    assert faults["bad_bytes"] >= 30
    assert faults["unknown_messages"] >= 1  # random bytes can also frame unknown ids
    assert faults["nonfinite_commands"] == 2
    assert faults["out_of_range_commands"] == 2
    assert err.count("further ones are counted") <= 6  # each kind logged once, not per packet


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_truth_log(plant_process, tmp_path, suffix):
    path = tmp_path / f"truth{suffix}"
    plant = plant_process("--log", str(path))
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        states = [c.step(TRIM) for _ in range(120)]
    code, _ = plant.stop()
    assert code == 0
    log = load_truth_log(path)
    assert len(log["time_s"]) == 121  # the initial row plus one per step
    assert log["time_s"][-1] == pytest.approx(1.2)
    assert log["V_m_s"][-1] == pytest.approx(states[-1].airspeed_m_s, abs=0.006)
    assert np.all(np.diff(log["time_s"]) > 0)


def _csv_rows(path) -> int:
    """Whole data rows in a truth CSV now (the header not counted)."""
    return max(0, path.read_bytes().count(b"\r\n") - 1)


def test_truth_log_after_kill_9_loses_at_most_the_last_99_rows(plant_process, tmp_path):
    """The truth CSV is written per 100 rows, and every 0.2 s of wall time (docs/performance.md): a plant
    killed by SIGKILL mid-flight leaves whole rows, the first ones of a plant that stopped cleanly, and
    loses at most the last 99 (where the 0.2 s writes fall depends on the machine's speed)."""
    logs = {}
    for name in ("killed", "clean"):
        path = tmp_path / f"{name}.csv"
        plant = plant_process("--log", str(path), "--config", str(NOISE_CONFIG))
        with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
            for _ in range(250):  # 251 rows with the initial one
                c.step(TRIM)
            if name == "killed":
                plant.proc.kill()
                plant.proc.wait()
        plant.stop()
        logs[name] = path.read_bytes()
    clean_rows = logs["clean"].split(b"\r\n")
    assert len(clean_rows) == 1 + 251 + 1  # header, rows, the empty string after the last CRLF
    assert logs["killed"] in (b"\r\n".join(clean_rows[: 1 + n]) + b"\r\n" for n in range(251 - 99, 252))


def test_a_quiet_lockstep_peer_finds_every_row_in_the_file(plant_process, tmp_path):
    """Rows held for the next 100-row write reach the file within LOG_FLUSH_PERIOD_S of wall time,
    while the plant runs on: a reader of a running plant's log sees up to the last step."""
    path = tmp_path / "t.csv"
    plant = plant_process("--log", str(path))
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        for _ in range(150):
            c.step(TRIM)
        deadline = time.monotonic() + PATIENCE_S
        while _csv_rows(path) < 151 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _csv_rows(path) == 151  # the initial row and one per step, not only the first 100
        assert plant.proc.poll() is None


def test_a_real_time_plant_writes_its_log_while_it_flies(plant_process, tmp_path):
    """In real time the held rows reach the file every LOG_FLUSH_PERIOD_S of wall time, not only per
    100 rows: a reader sees a count of rows between the 100-row writes while the plant flies."""
    path = tmp_path / "t.csv"
    plant = plant_process("--log", str(path), "--speedup", "1")
    seen = set()
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        c.step(TRIM)  # starts the clock
        deadline = time.monotonic() + PATIENCE_S
        while not any(n > 1 and n % 100 for n in seen) and time.monotonic() < deadline:
            seen.add(_csv_rows(path))
            time.sleep(0.02)
    assert any(n > 1 and n % 100 for n in seen), sorted(seen)


def test_xi_fixed_and_initial_state_flags(plant_process):
    plant = plant_process("--xi-fixed", "0.8", "--airspeed", "40", "--altitude", "3000")
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        s0 = c.hello()
        assert s0.airspeed_m_s == pytest.approx(40.0) and s0.alt_m == pytest.approx(3000.0)
        s = c.step(ActuatorCommand(-0.2, 40.0, 0.0))
        assert s.actuators.xi == pytest.approx(0.8)


def test_bad_flags_give_errors_not_tracebacks():
    import subprocess
    import sys

    for args in (["--sim", "udpout:1.2.3.4:5"], ["--speedup", "-1"], ["--xi-fixed", "2"], ["--log", "/tmp/x.txt"]):
        r = subprocess.run(
            [sys.executable, "-m", "sitl_plant.cli", "run", *args], capture_output=True, text=True, timeout=30
        )
        assert r.returncode == 2, (args, r.stderr)
        assert "error:" in r.stderr and "Traceback" not in r.stderr


def test_heartbeat_and_clean_sigterm(plant_process, tmp_path):
    path = tmp_path / "t.csv"
    plant = plant_process("--log", str(path))
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        c.hello()
        for _ in range(250):  # 250 rows: more than one flush block, not a multiple of it
            c.step(TRIM)
        mav = new_mavlink(2, 2)
        beats = 0
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:
            if select.select([c.sock], [], [], 0.1)[0]:
                beats += sum(m.get_type() == "HEARTBEAT" for m in mav.parse_buffer(c.sock.recv(65535)) or [])
    assert 2 <= beats <= 3  # 1 Hz on the wall clock while idle
    code, err = plant.stop()
    assert code == 0 and "stopped after 250 steps" in err
    assert len(load_truth_log(path)["time_s"]) == 251


def test_realtime_holds_the_last_command(plant_process):
    plant = plant_process("--speedup", "20")
    with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as c:
        c.step(ActuatorCommand(-0.3, 60.0, 0.2))
        for _ in range(100):
            s = c.receive_step()
    assert s.actuators.throttle_pct == pytest.approx(60.0, rel=1e-6)
    assert s.time_us >= 100 * 10_000


def test_plant_with_peer_flag_serves_only_that_address(plant_process):
    pilot_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pilot_sock.bind(("127.0.0.1", 0))
    pilot_port = pilot_sock.getsockname()[1]
    pilot_sock.close()  # SimClient binds its own; reserve the port via the flag below
    plant = plant_process("--peer", f"127.0.0.1:{pilot_port}")
    with SimClient.from_endpoint(plant.endpoint, timeout_s=0.5) as stranger:
        stranger.send(stranger.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(stranger.mav))
        with pytest.raises(SimLinkError):
            stranger.receive_step()  # not the named peer: no answer at all


def test_bad_peer_flag_is_one_line(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "sitl_plant.cli", "run", "--peer", "nohost"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "--peer must look like HOST:PORT" in r.stderr and "Traceback" not in r.stderr
