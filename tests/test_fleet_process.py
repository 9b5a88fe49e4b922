"""Several vehicles and the tools that find them, as processes on loopback: morph-gcs sitl --instance,
a 3-vehicle fleet with one learner over a router, and a learner stopped in the middle of a retrain."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import PATIENCE_S
from test_learning_loop import wait_for

from autopilot.learning.bundle import read_bundle
from autopilot.learning.bus import Keys, open_session
from autopilot.learning.dataset import save_span
from autopilot.learning.defaults import default_bundle_path
from gcs_tools.cli import main as gcs
from gcs_tools.client.gcs_client import GcsClient
from gcs_tools.client.tlog import load_tlog_columns
from gcs_tools.sitl.launch import LearnerProcess
from gcs_tools.sitl.ports import fleet_ports
from gcs_tools.sitl.stack import Fleet, Security
from morph_core.runfile import RUN_DIR_ENV
from morph_core.signing import signature_ok, write_key_file
from sitl_plant.recorder import load_truth_log

pytestmark = pytest.mark.process


@pytest.fixture
def run_env(tmp_path, monkeypatch):
    """A run directory of this test's own, for the processes it starts and for in-process calls."""
    monkeypatch.setenv(RUN_DIR_ENV, str(tmp_path / "run"))
    return {**os.environ, RUN_DIR_ENV: str(tmp_path / "run")}


def _lines_until(proc, pattern: str, timeout_s: float = 30.0) -> list[str]:
    seen, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if re.search(pattern, line):
            return seen
    raise AssertionError("not seen: " + pattern + "\n" + "".join(seen))


def test_an_instance_is_found_by_the_tools_and_records_its_logs(tmp_path, run_env, capsys):
    tlog, truth = tmp_path / "flight.tlog", tmp_path / "truth.csv"
    sitl = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gcs_tools.cli",
            "sitl",
            "--instance",
            "2",
            "--sim-port",
            "0",
            "--zenoh-listen",
            "tcp/127.0.0.1:0",
            "--no-learner",
            "--tlog",
            str(tlog),
            "--truth-log",
            str(truth),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=run_env,
        start_new_session=True,
    )
    learner = None
    try:
        out = "".join(_lines_until(sitl, "Ctrl-C stops all"))
        assert "system id 3" in out and "GCS link udpout:127.0.0.1:14552" in out
        assert "--connect udpin:127.0.0.1:14542" in out
        run_file = tmp_path / "run" / f"sitl-{sitl.pid}.json"
        doc = json.loads(run_file.read_text())
        assert [v["sysid"] for v in doc["vehicles"]] == [3] and doc["router"] is None
        capsys.readouterr()
        # no --connect, no --sysid, no --zenoh: the run file says where vehicle 3 is
        assert gcs(["--timeout", "5", "status", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["mode"] == "LOITER"
        assert gcs(["--timeout", "5", "mode", "GUIDED"]) == 0 and gcs(["--timeout", "5", "arm"]) == 0
        learner = LearnerProcess(None)  # as a user starts it: no endpoint given
        assert "serving vehicle 3 on model" in learner.banner and "(the vehicle's)" in learner.banner, learner.banner
        assert gcs(["--timeout", "5", "model", "current"]) == 0
        assert "model " in capsys.readouterr().out
        assert wait_for(lambda: truth.exists() and truth.stat().st_size > 50_000)
    finally:
        if learner is not None:
            learner.stop()
        os.killpg(sitl.pid, signal.SIGINT)  # Ctrl-C in a terminal: the whole group
        code = sitl.wait(20)
        err = sitl.stderr.read()
    assert code == 0 and "terminate called" not in err, err
    assert not (tmp_path / "run" / f"sitl-{sitl.pid}.json").exists()
    cols = load_truth_log(truth)
    assert cols["time_s"][-1] > 5.0
    seen = load_tlog_columns(tlog)
    armed = np.isfinite(seen["throttle_pct"])
    assert armed.any() and not armed.all(), "servo values before arming must not be drawn as flight data"


def test_three_vehicles_and_one_learner_over_a_router(tmp_path):
    vehicles = fleet_ports(
        count=3, sim_port=0, gcs=("udpin:127.0.0.1:0",), default_gcs=False, zenoh_listen="tcp/127.0.0.1:0"
    )
    with Fleet(vehicles, learner_args=["--adapt-every", "3", "--retrain-every", "0"], state_dir=tmp_path) as fleet:
        assert fleet.router is not None and "fleet" in fleet.learner.banner
        clients = [GcsClient(url, target_system=v.sysid) for url, v in zip(fleet.client_urls(), vehicles)]
        verdicts: dict[int, list[dict]] = {v.sysid: [] for v in vehicles}
        try:
            with open_session(connect=(fleet.router.endpoint,)) as bus:
                subs = [
                    bus.declare_subscriber(
                        Keys(s).model_status, lambda smp, s=s: verdicts[s].append(json.loads(smp.payload.to_bytes()))
                    )
                    for s in verdicts
                ]
                for g in clients:
                    g.wait_ready(10.0)
                    g.arm()

                def status(sysid):
                    replies = [r.ok for r in bus.get(Keys(sysid).learner_status, timeout=3.0) if r.ok is not None]
                    return json.loads(replies[0].payload.to_bytes()) if replies else {}

                assert wait_for(lambda: all(status(s).get("batches", 0) >= 10 for s in verdicts), PATIENCE_S), (
                    "flight data of some vehicle does not reach the learner"
                )
                assert status(2)["fleet"] == [1, 2, 3]
                # the learner proposes to each vehicle, and each vehicle judges the proposals made to it
                assert wait_for(lambda: all(verdicts.values()), PATIENCE_S), {s: len(v) for s, v in verdicts.items()}
                assert all(status(s)["published"] > 0 for s in verdicts)
                for sub in subs:
                    sub.undeclare()
        finally:
            for g in clients:
                g.close()
        for stack in fleet.stacks:
            assert stack.autopilot.alive() and stack.plant.alive()
    assert all(not s.plant.alive() and not s.autopilot.alive() for s in fleet.stacks)
    assert not fleet.router.alive() and not fleet.learner.alive()


def test_a_signed_fleet_with_a_keyed_learning_loop(tmp_path, capsys):
    """The security of morph-gcs sitl reaches every vehicle and the fleet learner: each vehicle signs with the
    MAVLink key, flies the signed model, and the learner takes its signed flight data and refuses nothing."""
    signing_key, loop_key = bytes(range(32)), b"the fleet's loop key"
    write_key_file(tmp_path / "gcs.key", signing_key)
    (tmp_path / "loop.key").write_bytes(loop_key)
    signed = tmp_path / "signed.morph"
    assert (
        gcs(
            [
                "model",
                "sign",
                str(default_bundle_path()),
                "--out",
                str(signed),
                "--key-file",
                str(tmp_path / "loop.key"),
            ]
        )
        == 0
    )
    capsys.readouterr()
    security = Security(signing_key_file=tmp_path / "gcs.key", model_key_file=tmp_path / "loop.key", model=signed)
    vehicles = fleet_ports(
        count=2, sim_port=0, gcs=("udpin:127.0.0.1:0",), default_gcs=False, zenoh_listen="tcp/127.0.0.1:0", sysid=4
    )
    with Fleet(
        vehicles,
        learner_args=["--adapt-every", "1000", "--retrain-every", "0"],
        state_dir=tmp_path / "s",
        security=security,
    ) as fleet:
        with GcsClient(fleet.client_urls()[1], target_system=None, signing_key=signing_key) as g:
            hb = g.wait_heartbeat(10.0)
            assert g.ts == 5 and signature_ok(signing_key, hb.get_msgbuf()), "the first vehicle heard, signing"
            g.wait_ready(10.0)
            g.arm()
            ground = ["--zenoh", fleet.router.endpoint, "--sysid", "5", "--key-file", str(tmp_path / "loop.key")]

            def learner_status() -> dict:
                """The learner's status for vehicle 5 ({} while it has not heard that vehicle: no answer yet)."""
                rc = gcs(["--timeout", "5", "learner", "status", "--json", *ground])
                out = capsys.readouterr().out
                return json.loads(out) if rc == 0 else {}

            assert wait_for(lambda: learner_status().get("batches", 0) >= 3, PATIENCE_S), (
                "no signed flight data at the learner"
            )
            status = learner_status()
            assert status["signed"] and status["refused"] == {} and status["fleet"] == [4, 5]
            assert gcs(["--timeout", "5", "model", "current", "--json", *ground]) == 0
            assert json.loads(capsys.readouterr().out)["sha256"] == read_bundle(signed.read_bytes()).digest
        for stack in fleet.stacks:
            assert stack.autopilot.alive() and stack.plant.alive()


def _dataset(directory, spans=(0.2, 0.6), n=4000):
    rng = np.random.default_rng(0)
    for xi in spans:
        x = np.column_stack(
            [
                rng.normal(40, 2, n),
                rng.normal(0.12, 0.02, n),
                rng.normal(0.12, 0.02, n),
                rng.normal(0, 0.05, n),
                rng.normal(5000, 10, n),
            ]
        )
        y = rng.normal(0, 1, (n, 5))
        save_span(
            directory,
            xi,
            {"t": np.arange(n) * 0.01, "x": x, "u": np.zeros((n, 2)), "xi": np.full(n, xi), "xdot": y, "y": y},
            {"minutes": n / 6000, "seed": 0},
        )


@pytest.mark.slow
def test_ctrl_c_in_the_middle_of_a_retrain_stops_cleanly(tmp_path, run_env):
    """The learner used to abort ("terminate called without an active exception") when it was stopped
    while torch trained on its worker thread."""
    _dataset(tmp_path / "data")
    learner = LearnerProcess(["tcp/127.0.0.1:9"], "--data", str(tmp_path / "data"), "--retrain-every", "0")
    try:
        endpoint = re.search(r"listening on (\S+?)[;,]", learner.banner).group(1)
        assert gcs(["learner", "retrain", "--zenoh", endpoint, "--iterations", "1000000"]) == 0

        def training():
            with open_session(connect=(endpoint,)) as s:
                replies = [r.ok for r in s.get(Keys(1).learner_status, timeout=3.0) if r.ok is not None]
            return replies and json.loads(replies[0].payload.to_bytes()).get("training")

        assert wait_for(training, PATIENCE_S), "the retrain did not start"
        learner.proc.send_signal(signal.SIGINT)
        # a learner that does not stop is killed at the deadline and fails the exit code; how fast it stops
        # is the machine's, not this test's verdict
        code, err = learner.stop(timeout_s=PATIENCE_S)
    finally:
        learner.stop()
    assert code == 0 and "terminate called" not in err and "Traceback" not in err, err
