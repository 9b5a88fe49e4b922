"""Several vehicles without processes: the port rule, run files, the fleet learner's pooling and its log."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_learning_loop import fly

from autopilot.learning.bundle import unpack_bundle
from autopilot.learning.bus import Keys, open_session, pack_flight_batch
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.learner import Learner, LearnerConfig
from autopilot.learning.learner_node import LearnerNode, Tally, pool_training_sets, sysid_of
from gcs_tools.sitl.ports import InstanceError, client_url, fleet_ports, offset_port
from gcs_tools.sitl.stack import Security, fleet_spin_us
from morph_core import runfile
from morph_core.spinwait import DEFAULT_BUDGET_US

# --- the port rule -----------------------------------------------------------------------


def test_a_fleet_polls_only_while_every_process_can_have_a_core():
    assert fleet_spin_us(1, cpus=2) == DEFAULT_BUDGET_US  # a plant and an autopilot on 2 cores
    assert fleet_spin_us(2, cpus=2) == 0  # four processes would poll each other off the cores
    assert fleet_spin_us(2, cpus=4) == DEFAULT_BUDGET_US
    assert fleet_spin_us(3, cpus=4) == 0
    assert fleet_spin_us(1, cpus=1) == 0


def test_instance_n_adds_n_to_every_port_and_flies_as_system_n_plus_1():
    (v,) = fleet_ports(instance=3)
    assert (v.instance, v.sysid, v.sim_port, v.zenoh_listen) == (3, 4, 14563, "tcp/127.0.0.1:7450")
    assert v.gcs == ("udpout:127.0.0.1:14553", "udpout:127.0.0.1:14543")
    assert v.scripts_output == "udpout:127.0.0.1:14543"


def test_a_fleet_of_ten_keeps_every_port_apart_and_an_eleventh_is_refused():
    fleet = fleet_ports(count=10)
    ports = [p for v in fleet for p in (v.sim_port, *(int(u.rsplit(":", 1)[1]) for u in v.gcs))]
    zenoh_ports = [int(v.zenoh_listen.rsplit(":", 1)[1]) for v in fleet]
    assert len(set(ports)) == len(ports) == 30 and len(set(zenoh_ports)) == 10
    assert [v.sysid for v in fleet] == list(range(1, 11))
    with pytest.raises(InstanceError, match="port rule"):
        fleet_ports(count=11)
    with pytest.raises(InstanceError, match="beyond 255"):
        fleet_ports(count=3, sysid=254)


def test_free_ports_stay_free_and_explicit_ones_are_offset():
    fleet = fleet_ports(
        count=3,
        sim_port=0,
        gcs=("udpin:0.0.0.0:14600", "udpin:127.0.0.1:0"),
        default_gcs=False,
        zenoh_listen="tcp/127.0.0.1:0",
        sysid=20,
    )
    assert [v.sim_port for v in fleet] == [0, 0, 0]
    assert [v.gcs for v in fleet] == [
        ("udpin:0.0.0.0:14600", "udpin:127.0.0.1:0"),
        ("udpin:0.0.0.0:14601", "udpin:127.0.0.1:0"),
        ("udpin:0.0.0.0:14602", "udpin:127.0.0.1:0"),
    ]
    assert {v.zenoh_listen for v in fleet} == {"tcp/127.0.0.1:0"} and [v.sysid for v in fleet] == [20, 21, 22]
    assert offset_port("tcp/127.0.0.1:7447#iface=lo", 2) == "tcp/127.0.0.1:7449#iface=lo"


def test_the_client_url_prefers_a_listening_link_then_the_scripts_output():
    links = [
        ("udpout:127.0.0.1:14551", None),
        ("udpout:127.0.0.1:14541", None),
        ("udpin:0.0.0.0:0", "udpin:0.0.0.0:40001"),
    ]
    assert client_url(links, "udpout:127.0.0.1:14541") == "udpout:127.0.0.1:40001"
    assert client_url(links[:2], "udpout:127.0.0.1:14541") == "udpin:127.0.0.1:14541"
    assert client_url([("tcpin:127.0.0.1:5760", "tcpin:127.0.0.1:5760")], None) is None


def test_sitl_security_reaches_each_child_as_its_own_flags():
    """morph-gcs sitl used to start its vehicles without any key: the flags must reach each child by its name."""
    full = Security(
        signing_key_file=Path("gcs.key"),
        no_signing=True,
        model_key_file=Path("loop.key"),
        model=Path("signed.morph"),
        zenoh_config=Path("autopilot.json5"),
        learner_zenoh_config=Path("learner.json5"),
        allow_unsigned_models=True,
    )
    assert full.autopilot_args() == [
        "--signing-key",
        "gcs.key",
        "--no-signing",
        "--model-key-file",
        "loop.key",
        "--model",
        "signed.morph",
        "--zenoh-config",
        "autopilot.json5",
        "--allow-unsigned-models",
    ]
    assert full.learner_args() == [
        "--key-file",
        "loop.key",
        "--model",
        "signed.morph",
        "--zenoh-config",
        "learner.json5",
        "--allow-unsigned-models",
    ]
    assert Security().autopilot_args() == [] == Security().learner_args()
    shared = Security(zenoh_config=Path("client.json5"))
    assert shared.learner_args() == ["--zenoh-config", "client.json5"], "the learner joins the same router by default"
    assert Security(signing_key_file=Path("gcs.key")).learner_args() == [], "the learner speaks no MAVLink"


def test_morph_gcs_sitl_takes_the_security_flags():
    from gcs_tools.cli import _parser

    args = _parser().parse_args(
        [
            "sitl",
            "--signing-key",
            "g.key",
            "--model-key-file",
            "l.key",
            "--model",
            "m.morph",
            "--zenoh-config",
            "a.json5",
            "--learner-zenoh-config",
            "l.json5",
            "--allow-unsigned-models",
            "--no-signing",
        ]
    )
    assert (Path(args.signing_key), args.model_key_file, args.model, args.zenoh_config, args.learner_zenoh_config) == (
        Path("g.key"),
        Path("l.key"),
        Path("m.morph"),
        Path("a.json5"),
        Path("l.json5"),
    )
    assert args.allow_unsigned_models and args.no_signing


# --- run files ---------------------------------------------------------------------------


@pytest.fixture
def run_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(runfile.RUN_DIR_ENV, str(tmp_path / "run"))
    return tmp_path / "run"


def vehicle(sysid, **kw):
    return {
        "instance": sysid - 1,
        "sysid": sysid,
        "client": f"udpin:127.0.0.1:{14539 + sysid}",
        "zenoh": [f"tcp/127.0.0.1:{7446 + sysid}"],
        **kw,
    }


def test_a_run_file_tells_where_each_vehicle_is(run_dir):
    assert runfile.find_vehicle(None) is None and runfile.zenoh_endpoints(2) is None
    path = runfile.write_run_file([vehicle(1), vehicle(2)], "tcp/127.0.0.1:40000")
    assert path.parent == run_dir and json.loads(path.read_text())["pid"] == os.getpid()
    run, v = runfile.find_vehicle(2)
    assert v["client"] == "udpin:127.0.0.1:14541"
    assert runfile.zenoh_endpoints(2) == ["tcp/127.0.0.1:40000"]  # the fleet's router
    assert runfile.fleet_router() == "tcp/127.0.0.1:40000"
    with pytest.raises(runfile.RunFileError, match="say which with --sysid"):
        runfile.find_vehicle(None)
    assert runfile.find_vehicle(9) is None


def test_run_files_of_gone_launchers_and_hostile_ones_are_skipped(run_dir):
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    run_dir.mkdir(parents=True)
    stale = run_dir / f"sitl-{gone}.json"
    stale.write_text(
        json.dumps(
            {"format": "morph-sitl-run", "version": 1, "pid": int(gone), "router": None, "vehicles": [vehicle(1)]}
        )
    )
    hostile = {
        "garbage": b"\x00\xff" * 100,
        "truncated": b'{"format": "morph-sitl-run", "vers',
        "wrongtype": json.dumps(
            {"format": "morph-sitl-run", "version": 1, "pid": os.getpid(), "vehicles": [{"sysid": "1", "zenoh": 5}]}
        ).encode(),
        "nan": b'{"format": "morph-sitl-run", "version": 1, "pid": NaN, "vehicles": []}',
        "list": b"[1, 2, 3]",
    }
    for name, blob in hostile.items():
        (run_dir / f"sitl-{name}.json").write_bytes(blob)
    assert runfile.live_runs() == [] and not stale.exists()
    runfile.write_run_file([vehicle(1)], None)
    assert runfile.zenoh_endpoints(None) == ["tcp/127.0.0.1:7447"]


def test_two_launchers_with_the_same_system_id_are_ambiguous(run_dir):
    runfile.write_run_file([vehicle(1)], None)
    other = run_dir / "sitl-1.json"  # pid 1 is alive (init)
    other.write_text(
        json.dumps({"format": "morph-sitl-run", "version": 1, "pid": 1, "router": None, "vehicles": [vehicle(1)]})
    )
    with pytest.raises(runfile.RunFileError, match="give the endpoint"):
        runfile.find_vehicle(1)


# --- the fleet learner --------------------------------------------------------------------


def test_keys_name_their_vehicle():
    assert sysid_of("morph/12/flight_data") == 12 and sysid_of(Keys(3).model_status) == 3
    for key in ("morph/0/flight_data", "morph/x/flight_data", "other/1/flight_data", "morph", "morph/999/a"):
        assert sysid_of(key) is None


@pytest.fixture(scope="module")
def design():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from morph_core.airframe import load_airframe

    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def base():
    return unpack_bundle(default_bundle_path().read_bytes())


def test_a_fleet_retrains_where_no_vehicle_alone_could(airframe, design, base):
    """Vehicle 1 flew at span 0.2, vehicle 2 at 0.6: each alone has one span, pooled they have two."""
    config = LearnerConfig(retrain_min_samples=500, classifier_iterations=5)
    one, two = Learner(design, base, config), Learner(design, base, config)
    one.add_batch(fly(airframe, design, 0.2, 12.0))
    two.add_batch(fly(airframe, design, 0.6, 12.0, seed=1))
    with pytest.raises(Exception, match="two spans"):
        one.retrain(iterations=3)
    sets = pool_training_sets([one.training_sets(), two.training_sets()])
    assert [d["xi"] for d in sets] == [0.2, 0.6]
    assert [len(d["t"]) for d in sets] == [len(one.training_sets()[0]["t"]), len(two.training_sets()[0]["t"])]
    blob = one.retrain(iterations=3, sets=sets)
    meta, arrays, _ = unpack_bundle(blob)
    assert sorted(arrays["xi"].tolist()) == [0.2, 0.6] and meta["update"]["samples"] == {
        "0.2": len(sets[0]["t"]),
        "0.6": len(sets[1]["t"]),
    }


def test_routine_adaptations_are_one_summary_line_not_two_lines_each(airframe, design, base, caplog):
    flight = fly(airframe, design, 0.2, 25.0)
    with open_session() as session:
        node = LearnerNode(
            session,
            lambda sysid: Learner(design, base, LearnerConfig(adapt_every=300, adapt_window=600)),
            serve={7},
            summary_period_s=3600.0,
        )
        try:
            caplog.set_level(logging.DEBUG, logger="learner")
            v = node.vehicle(7)
            caplog.clear()
            for i in range(0, 2400, 100):
                node._on_data(v, pack_flight_batch({k: c[i : i + 100] for k, c in flight.items()}, {}))
            proposed = list(v.proposals)
            assert len(proposed) >= 4
            for k, digest in enumerate(proposed):
                verdict = {
                    "accepted": k % 2 == 0,
                    "digest": digest,
                    "reason": "ok" if k % 2 == 0 else "less accurate on recent flight data (0.2 vs 0.1)",
                }
                node._on_status(v, json.dumps(verdict).encode())
            node._on_status(v, b"\xff not json")  # hostile verdicts are dropped
            node._on_status(v, b"[1, 2]")
            assert not [r for r in caplog.records if r.levelno >= logging.INFO]
            node.log_summary()
            info = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
            accepted = (len(proposed) + 1) // 2
            assert info == [
                f"vehicle 7, last 3600 s: {len(proposed)} online adaptations proposed, {accepted} "
                f"accepted, {len(proposed) - accepted} rejected ({len(proposed) - accepted}x less "
                f"accurate on recent flight data); model {v.learner.model.digest[:12]}"
            ]
            assert Tally().line() is None
        finally:
            node.close()


def test_the_node_answers_status_for_each_vehicle_it_serves(design, base):
    with open_session() as session:
        node = LearnerNode(session, lambda sysid: Learner(design, base), serve=None)
        try:
            node.vehicle(2)
            node.vehicle(5)
            replies = [
                json.loads(r.ok.payload.to_bytes())
                for r in session.get("morph/*/learner/status", timeout=2.0)
                if r.ok is not None
            ]
            assert sorted(r["sysid"] for r in replies) == [2, 5] and all(r["fleet"] == [2, 5] for r in replies)
            one = [
                json.loads(r.ok.payload.to_bytes())
                for r in session.get(Keys(5).learner_status, timeout=2.0)
                if r.ok is not None
            ]
            assert [r["sysid"] for r in one] == [5]
        finally:
            node.close()


def test_hostile_flight_batches_are_dropped_counted_and_reported_once(design, base, caplog):
    from autopilot.flightlog import COLUMNS
    from autopilot.learning.bundle import pack_bundle

    good = {c: np.full(100, 0.2) for c in COLUMNS}
    hostile = [
        b"",
        b"\x00" * 64,
        default_bundle_path().read_bytes()[:500],
        default_bundle_path().read_bytes(),  # a model, not a batch
        pack_flight_batch({c: np.zeros(100) for c in COLUMNS[:3]}, {}),  # columns missing
        pack_flight_batch({c: np.zeros((50, 2)) for c in COLUMNS}, {}),  # not one-dimensional
        pack_bundle({"kind": "flight_batch"}, {**good, "time_s": np.arange(7.0)}),
    ]  # unequal lengths
    with open_session() as session:
        node = LearnerNode(session, lambda sysid: Learner(design, base), serve={4})
        try:
            v = node.vehicle(4)
            caplog.set_level(logging.WARNING, logger="learner")
            for blob in hostile * 3:
                node._on_data(v, blob)
            node.events.put(("data", 4, b"garbage"))
            node.step(timeout_s=0.5)
            assert node.bad_batches >= 3 * 7 + 1 and node.status(4)["bad_batches"] == node.bad_batches
            warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
            assert len(warnings) == len({r.getMessage().split(":")[2] for r in warnings}) <= 4
            assert v.learner.batches == 0
        finally:
            node.close()
