"""The secured multi-machine setup on loopback: a throwaway CA made here, ``morph-gcs router --generate``,
the router from its config, and the autopilot, the learner and ``morph-gcs`` each joining with one flag.
A peer without credentials cannot open a session; a role with credentials cannot write another's keys."""

from __future__ import annotations

import json
import shutil
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from autopilot.learning.bundle import pack_bundle, read_bundle, save_bundle, unpack_bundle
from autopilot.learning.bus import Keys, zenoh_config
from autopilot.learning.defaults import default_bundle_path
from gcs_tools.bench.bus import throwaway_pki
from gcs_tools.cli import main as gcs
from gcs_tools.learning.router_config import ROLES
from gcs_tools.sitl.launch import RouterProcess

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
KEY = b"the loop's shared key"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A throwaway CA valid for a day and a router certificate it signed for localhost / 127.0.0.1."""
    d = tmp_path_factory.mktemp("pki")
    ca, cert, key = throwaway_pki(d)
    assert (ca.name, cert.name, key.name) == ("ca.pem", "router.pem", "router.key")
    return d


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def configs(pki, tmp_path) -> dict[str, Path]:
    out = tmp_path / "router"
    port = _free_port()
    assert (
        gcs(
            [
                "router",
                "--generate",
                str(out),
                "--host",
                "localhost",
                "--port",
                str(port),
                "--cert",
                str(pki / "router.pem"),
                "--key",
                str(pki / "router.key"),
                "--ca",
                str(pki / "ca.pem"),
            ]
        )
        == 0
    )
    files = {name: out / f"{name}.json5" for name in ("router", *ROLES)}
    files["credentials"] = out / "credentials.txt"
    files["port"] = port
    return files


def _session(config: Path | None, **kw) -> zenoh.Session:
    return zenoh.open(zenoh_config(listen=None, connect=None, mode=None, config_file=config, **kw))


def test_generated_files_are_private_and_name_the_router(configs, pki):
    for name in ("router", *ROLES, "credentials"):
        assert stat.S_IMODE(configs[name].stat().st_mode) == 0o600, name
    client = json.loads(configs["learner"].read_text())
    assert client["connect"]["endpoints"] == [f"tls/localhost:{configs['port']}"]
    assert client["transport"]["auth"]["usrpwd"]["user"] == "learner"
    assert Path(client["transport"]["link"]["tls"]["root_ca_certificate"]).is_absolute()
    users = dict(line.split(":", 1) for line in configs["credentials"].read_text().split())
    assert set(users) == set(ROLES) and len(set(users.values())) == 3
    assert (
        gcs(
            [
                "router",
                "--generate",
                str(pki / "x"),
                "--host",
                "localhost",
                "--cert",
                str(pki / "missing.pem"),
                "--key",
                str(pki / "router.key"),
                "--ca",
                str(pki / "ca.pem"),
            ]
        )
        == 2
    )
    assert gcs(["router", "--generate", str(pki / "x"), "--cert", str(pki / "router.pem")]) == 2


def test_no_credentials_no_session_and_each_role_writes_only_its_own_keys(configs, pki, tmp_path):
    with _session(configs["router"]):
        endpoint = f"tls/localhost:{configs['port']}"
        keyless = tmp_path / "keyless.json5"
        keyless.write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [endpoint]},
                    "transport": {"link": {"tls": {"root_ca_certificate": str(pki / "ca.pem")}}},
                }
            )
        )
        wrong = json.loads(configs["gcs"].read_text())
        wrong["transport"]["auth"]["usrpwd"]["password"] = "guessed"
        (tmp_path / "wrong.json5").write_text(json.dumps(wrong))
        no_ca = json.loads(configs["gcs"].read_text())
        del no_ca["transport"]["link"]["tls"]
        (tmp_path / "no_ca.json5").write_text(json.dumps(no_ca))
        for bad in (keyless, tmp_path / "wrong.json5", tmp_path / "no_ca.json5"):
            with pytest.raises(zenoh.ZError):
                _session(bad)
        with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
            zenoh.open(zenoh_config(mode="client", connect=(f"tcp/127.0.0.1:{configs['port']}",)))

        autopilot, learner, ground = (_session(configs[r]) for r in ROLES)
        # A peer without credentials opens (peers retry in the background) but is never connected.
        stranger = zenoh.open(zenoh_config(mode="peer", connect=(endpoint,), listen=()))
        try:
            got: dict[str, list] = {"update": [], "data": [], "retrain": []}
            keys = Keys(1)
            autopilot.declare_subscriber(keys.model_update, lambda s: got["update"].append(s.payload.to_string()))
            learner.declare_subscriber(keys.flight_data, lambda s: got["data"].append(s.payload.to_string()))
            learner.declare_subscriber(keys.learner_retrain, lambda s: got["retrain"].append(s.payload.to_string()))
            autopilot.declare_queryable(keys.model_current, lambda q: q.reply(keys.model_current, "the model"))
            time.sleep(0.5)
            assert list(stranger.info.routers_zid()) == []
            stranger.put(keys.model_update, "stranger")
            assert [r for r in stranger.get(keys.model_current, timeout=1.0) if r.ok is not None] == []
            autopilot.put(keys.flight_data, "autopilot data")
            ground.put(keys.flight_data, "forged data")  # gcs may not write flight data
            autopilot.put(keys.learner_retrain, "forged retrain")  # the autopilot may not ask for retrains
            learner.put(keys.model_update, "learner update")
            ground.put(keys.model_update, "gcs update")
            ground.put(keys.learner_retrain, "gcs retrain")
            ground.declare_queryable(keys.model_current, lambda q: q.reply(keys.model_current, "a fake model"))
            time.sleep(0.5)
            answers = [r.ok.payload.to_string() for r in learner.get(keys.model_current, timeout=1.0) if r.ok]
            assert {k: sorted(v) for k, v in got.items()} == {
                "update": ["gcs update", "learner update"],
                "data": ["autopilot data"],
                "retrain": ["gcs retrain"],
            }
            assert answers == ["the model"]
        finally:
            for s in (stranger, autopilot, learner, ground):
                s.close()


@pytest.mark.process
def test_the_loop_through_the_secured_router_with_one_flag_each(configs, tmp_path, capsys):
    from test_learning_loop import wait_for

    from gcs_tools import Sitl
    from gcs_tools.sitl.launch import LearnerProcess

    key_file = tmp_path / "loop.key"
    key_file.write_bytes(KEY)
    meta, arrays, _ = unpack_bundle(default_bundle_path().read_bytes())
    initial = tmp_path / "initial.morph"
    save_bundle(initial, {**meta, "note": "initial"}, arrays, KEY)
    router = RouterProcess(config=configs["router"])
    sitl = learner = None
    try:
        sitl = Sitl(
            autopilot_args=[
                "--zenoh-config",
                str(configs["autopilot"]),
                "--model-key-file",
                str(key_file),
                "--model",
                str(initial),
            ]
        )
        learner = LearnerProcess(
            [],
            "--zenoh-config",
            str(configs["learner"]),
            "--key-file",
            str(key_file),
            "--model",
            str(initial),
            "--adapt-every",
            "1000",
            "--retrain-every",
            "0",
        )
        assert "the vehicle's" in learner.banner
        ground = ["--zenoh-config", str(configs["gcs"]), "--key-file", str(key_file)]
        sitl.client.arm()

        def learner_status() -> dict:
            assert gcs(["learner", "status", "--json", *ground]) == 0
            out = capsys.readouterr().out
            return json.loads(out[out.index("{") :])

        assert wait_for(lambda: learner_status()["batches"] > 3, 30.0), "no flight data at the learner"
        assert gcs(["model", "current", "--out", str(tmp_path / "flying.morph"), *ground]) == 0
        assert (
            read_bundle((tmp_path / "flying.morph").read_bytes(), KEY).digest
            == read_bundle(initial.read_bytes()).digest
        )
        capsys.readouterr()
        assert gcs(["learner", "retrain", "--iterations", "2", *ground]) == 0

        def retrain_taken() -> bool:  # taken: it ran and failed (one span in the buffers), never refused
            status = learner_status()
            assert status["refused"] == {}
            return "retrain failed" in status["last_error"]

        assert wait_for(retrain_taken, 30.0), "the signed retrain request did not reach the learner"
        (tmp_path / "unsigned.morph").write_bytes(pack_bundle({**meta, "note": "unsigned"}, arrays))
        assert gcs(["model", "push", str(tmp_path / "unsigned.morph"), *ground]) == 1
        assert "not signed" in capsys.readouterr().out
        # Without credentials morph-gcs cannot even join.
        assert gcs(["--timeout", "2", "model", "current", "--zenoh", f"tls/localhost:{configs['port']}"]) == 2
        assert "no vehicle on the zenoh network" in capsys.readouterr().err
        assert sitl.autopilot.alive() and learner.alive()
    finally:
        if learner is not None:
            learner.stop()
        if sitl is not None:
            sitl.stop()
        router.stop()


@pytest.mark.process
def test_a_sitl_fleet_joins_the_secured_router_with_its_configs(configs, tmp_path, capsys):
    """morph-gcs sitl --zenoh-config/--learner-zenoh-config: every autopilot and the learner join the secured
    router in client mode, no router of the fleet's own is started, and the ground reaches both through it."""
    from test_learning_loop import wait_for

    from gcs_tools.sitl.ports import fleet_ports
    from gcs_tools.sitl.stack import Fleet, Security

    key_file = tmp_path / "loop.key"
    key_file.write_bytes(KEY)
    meta, arrays, _ = unpack_bundle(default_bundle_path().read_bytes())
    initial = tmp_path / "initial.morph"
    save_bundle(initial, meta, arrays, KEY)
    security = Security(
        model_key_file=key_file,
        model=initial,
        zenoh_config=configs["autopilot"],
        learner_zenoh_config=configs["learner"],
    )
    vehicles = fleet_ports(
        count=2, sim_port=0, gcs=("udpin:127.0.0.1:0",), default_gcs=False, zenoh_listen="tcp/127.0.0.1:0"
    )
    router = RouterProcess(config=configs["router"])
    try:
        with Fleet(
            vehicles,
            learner_args=["--adapt-every", "1000", "--retrain-every", "0"],
            state_dir=tmp_path / "s",
            security=security,
        ) as fleet:
            assert fleet.router is None and "fleet" in fleet.learner.banner
            assert all(s.autopilot.zenoh_locators == [] for s in fleet.stacks), "client mode: nothing listens"
            ground = ["--zenoh-config", str(configs["gcs"]), "--key-file", str(key_file), "--sysid", "2"]

            def learner_status() -> dict | None:
                """The learner's status for vehicle 2; None while it has not heard that vehicle (no answer yet)."""
                rc = gcs(["--timeout", "5", "learner", "status", "--json", *ground])
                out = capsys.readouterr().out
                return json.loads(out) if rc == 0 else None

            def heard_both() -> bool:
                status = learner_status()
                return status is not None and status["fleet"] == [1, 2]

            assert wait_for(heard_both, 60.0), "the learner did not hear both"
            assert learner_status()["refused"] == {} and learner_status()["signed"]
            assert gcs(["--timeout", "5", "model", "current", "--json", *ground]) == 0
            assert json.loads(capsys.readouterr().out)["sha256"] == read_bundle(initial.read_bytes()).digest
    finally:
        router.stop()


HOSTILE_CONFIGS = [
    None,
    b"{mode: ",
    b'{"modex": 1}',
    b'{"mode": 5}',
    b"\xff\xfe\x00junk",
    b'{"connect": {"endpoints": "tcp/1.2.3.4:1"}}',
]


@pytest.mark.parametrize("content", HOSTILE_CONFIGS)
def test_a_bad_zenoh_config_is_refused_in_one_line(tmp_path, content):
    from autopilot.learning.bus import BusConfigError

    path = tmp_path / "bad.json5"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(BusConfigError) as info:
        zenoh_config(listen=None, connect=None, mode=None, config_file=path)
    assert "\n" not in str(info.value) and "bad.json5" in str(info.value) and ".rs:" not in str(info.value)


@pytest.mark.parametrize("content", HOSTILE_CONFIGS[:2])
def test_a_bad_zenoh_config_ends_every_cli_in_one_line_and_exit_2(tmp_path, content):
    path = tmp_path / "bad.json5"
    if content is not None:
        path.write_bytes(content)
    runs = [
        [
            sys.executable,
            "-m",
            "autopilot.cli",
            "--state-dir",
            str(tmp_path / "s"),
            "--no-default-gcs",
            "--gcs",
            "udpin:127.0.0.1:0",
            "--zenoh-config",
            str(path),
            "--allow-unsigned-models",
        ],
        [
            sys.executable,
            "-m",
            "autopilot.learning.learner_node",
            "--zenoh-config",
            str(path),
            "--allow-unsigned-models",
        ],
        [sys.executable, "-m", "gcs_tools.cli", "--timeout", "1", "model", "current", "--zenoh-config", str(path)],
        [sys.executable, "-m", "gcs_tools.cli", "router", "--config", str(path)],
    ]
    for argv in runs:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and "bad.json5" in lines[0], (argv[2], done.stderr)
