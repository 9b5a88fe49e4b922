"""Every command line: bad input ends in one clear line and a non-zero exit, never a traceback;
every argument has help; every program has --version."""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
from importlib import metadata

import pytest

from autopilot import cli as autopilot_cli
from autopilot.learning import learner_node
from autopilot.learning.defaults import default_bundle_path
from gcs_tools import cli as gcs_cli
from morph_core.runfile import RUN_DIR_ENV
from sitl_plant import cli as plant_cli

PROGRAMS = {
    "morph-gcs": gcs_cli,
    "sitl-plant": plant_cli,
    "morph-autopilot": autopilot_cli,
    "morph-learner": learner_node,
}


@pytest.fixture(autouse=True)
def isolated(tmp_path, monkeypatch):
    """No run file of another SITL on this machine, no files outside tmp_path, SIGTERM left as it was."""
    monkeypatch.setenv(RUN_DIR_ENV, str(tmp_path / "run"))
    monkeypatch.chdir(tmp_path)
    handler = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, handler)


@pytest.fixture
def files(tmp_path):
    """Hostile inputs: missing, garbage, truncated, wrong type; and ports that are taken or closed."""
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(bytes(range(256)) * 4)
    toml = tmp_path / "bad.toml"
    toml.write_text('[integration]\nstep_s = { value = nan, unit = "s" }\n[[[\n')
    truncated = tmp_path / "half.morph"
    blob = default_bundle_path().read_bytes()
    truncated.write_bytes(blob[: len(blob) // 2])
    from autopilot.learning.bundle import pack_bundle, unpack_bundle

    meta, arrays, _ = unpack_bundle(blob)
    absurd = tmp_path / "absurd.morph"  # finite, well formed, and weights of 1e300
    absurd.write_bytes(pack_bundle(meta, {**arrays, "phi.0.weight": arrays["phi.0.weight"] * 1e300}))
    fewer = tmp_path / "fewer.morph"  # a model of two spans, where the shipped one has six
    fewer.write_bytes(
        pack_bundle(
            meta,
            {
                **arrays,
                "a": arrays["a"][:2],
                "xi": arrays["xi"][:2],
                "rho.3.weight": arrays["rho.3.weight"][:2],
                "rho.3.bias": arrays["rho.3.bias"][:2],
            },
        )
    )
    wind = tmp_path / "wind.toml"
    wind.write_text('[steady]\nalong_track_m_s = { value = nan, unit = "m/s", source = "hostile" }\n')
    csv = tmp_path / "truth.csv"
    csv.write_text("time_s,V_m_s\n0,nan,inf,abc\n")
    tlog = tmp_path / "junk.tlog"
    tlog.write_bytes(b"\xfd\x09" * 500)
    summary = tmp_path / "summary.json"
    summary.write_text('{"reached": "all of them"}')
    notdir = tmp_path / "a_file"
    notdir.write_text("x")
    empty = tmp_path / "empty.waypoints"  # a QGC WPL file of no items
    empty.write_text("QGC WPL 110\n")
    home_only = tmp_path / "home.waypoints"
    home_only.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.4\t8.5\t5000\t1\n")
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    tcp = socket.socket()
    tcp.bind(("127.0.0.1", 0))
    tcp.listen()
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    closed_port = closed.getsockname()[1]
    closed.close()
    yield {
        "garbage": str(garbage),
        "toml": str(toml),
        "truncated": str(truncated),
        "csv": str(csv),
        "wind": str(wind),
        "absurd": str(absurd),
        "fewer": str(fewer),
        "tlog": str(tlog),
        "summary": str(summary),
        "dir": str(tmp_path),
        "notdir": str(notdir),
        "empty": str(empty),
        "home_only": str(home_only),
        "udp": udp.getsockname()[1],
        "tcp": tcp.getsockname()[1],
        "closed": closed_port,
    }
    udp.close()
    tcp.close()


# (argv with {placeholders}, a fragment the one line must contain)
GCS_CASES = [
    (["--connect", "foo:bar", "status"], "--connect"),
    (["--connect", "udpin:127.0.0.1:99999", "status"], "0..65535"),
    (["status", "--connect", "udpin:127.0.0.1:{udp}", "--timeout", "1"], "Address already in use"),
    (["status", "--connect", "tcp:127.0.0.1:{closed}", "--timeout", "1"], "refused"),
    (["--timeout", "-1", "status"], "greater than 0"),
    (["status", "--timeout", "0"], "greater than 0"),
    (["status", "--timeout", "nan"], "finite"),
    (["--sysid", "0", "status"], "1..255"),
    (["params", "set", "NAME", "abc"], "must be a number"),
    (["params", "set", "LQR_Q_H", "inf"], "finite"),
    (["params", "set", "LQR_Q_H"], "needs NAME VALUE"),
    (["params", "get"], "needs at least one NAME"),
    (["params", "delete", "X"], "invalid choice"),
    (["watch", "--rate", "0"], "greater than 0"),
    (["watch", "--rate", "-1"], "greater than 0"),
    (["watch", "--count", "0"], "1 or more"),
    (["mission", "upload"], "needs a FILE"),
    (["mission", "upload", "/nonexistent/m.waypoints"], "cannot read mission file"),
    (["mission", "upload", "{garbage}"], "not a text file"),
    (["fly", "{garbage}"], "not a text file"),
    (["mission", "upload", "{empty}"], "holds no items: nothing to upload"),  # it would clear the mission
    (["mission", "upload", "{home_only}"], "holds only home (item 0)"),
    (["fly", "{empty}"], "holds no items: nothing to fly"),
    (["plot", "{tlog}", "--format", "jpg"], "formats are png, pdf, svg"),
    (["plot", "{tlog}", "--out", "flight.jpg"], "a figure is .png, .pdf or .svg"),
    (["fly", "m.plan", "--flight-timeout", "-5"], "greater than 0"),
    (["mode"], "required"),
    (["plot", "/nonexistent.tlog"], "does not exist"),
    (["plot", "{tlog}"], "no ATTITUDE"),
    (["plot", "{csv}"], "not a plant truth log"),
    (["plot", "{garbage}"], "unknown log type"),
    (["plot", "{tlog}", "--summary", "{summary}"], "not a fly --json summary"),
    (
        ["model", "push", "/nonexistent.morph", "--zenoh", "tcp/127.0.0.1:{closed}", "--timeout", "1"],
        "cannot read /nonexistent.morph",
    ),
    (["model", "push", "--zenoh", "tcp/127.0.0.1:{closed}"], "needs BUNDLE"),
    (["model", "current", "--zenoh", "bad"], "not a zenoh endpoint"),
    (["model", "current", "--zenoh", "tcp/127.0.0.1:99999"], "0..65535"),
    (["model", "status", "--seconds", "-1"], "0 or more"),
    (["learner", "retrain", "--iterations", "0"], "1 or more"),
    (["--timeout", "0.5", "learner", "status", "--zenoh", "tcp/127.0.0.1:{closed}"], "no learner"),
    (["router", "--listen", "tcp/127.0.0.1:{tcp}"], "address already in use"),
    (["router", "--listen", "foo"], "not a zenoh endpoint"),
    (["sitl", "--instance", "10"], "port rule"),
    (["sitl", "--instance", "8", "--count", "3"], "port rule"),
    (["sitl", "--count", "0"], "1 or more"),
    (["sitl", "--speedup", "0"], "greater than 0"),
    (["sitl", "--spin-us", "-1"], "0 or more"),
    (["sitl", "--controller", "pid"], "unknown controller 'pid'"),
    (["sitl", "--controller", "no_such_module_x:Ctl"], "no module named 'no_such_module_x'"),
    (["sitl", "--controller", "{garbage}.py:Ctl"], "no file"),
    (["sitl", "--controller", "outside_controllers:NotAController"], "not a controller"),
    (["sitl", "--sim-port", "70000"], "0..65535"),
    (["sitl", "--gcs", "serial:/dev/ttyS0"], "--gcs"),
    (["sitl", "--zenoh-listen", "7447"], "not a zenoh endpoint"),
    (["sitl", "--sim-port", "{udp}", "--no-learner", "--no-default-gcs"], "Address already in use"),
    (["sitl", "--signing-key", "{garbage}"], "64 hexadecimal"),
    (["--signing-key", "{garbage}", "sitl"], "64 hexadecimal"),
    (["sitl", "--state-dir", "{notdir}"], "is a file: give a directory"),
    (["sitl", "--model-key-file", "/nonexistent.key"], "No such file"),
    (["sitl", "--wind", "hurricane"], "unknown wind 'hurricane'"),
    (["sitl", "--wind", "{wind}"], "finite"),
    (["sitl", "--wind", "{garbage}"], "not valid TOML"),
    (["--signing-key", "{garbage}", "status"], "64 hexadecimal"),
    (["signing", "setup"], "needs --signing-key FILE"),
    (["signing", "status", "--signing-key", "/nonexistent.key"], "cannot read"),
    (["model", "sign", "{truncated}"], "needs BUNDLE, --out and --key-file"),
    (["model", "current", "--zenoh-config", "{garbage}"], "garbage.bin"),
    (["router", "--generate", "{dir}/r", "--host", "localhost"], "needs --cert, --key, --ca"),
    (["router", "--config", "/nonexistent.json5"], "/nonexistent.json5"),
    (["openloop", "--duration", "0"], "greater than 0"),
    (["collect", "--out", "d", "--spans", "0,abc"], "comma-separated"),
    (["collect", "--out", "d", "--spans", "0,2"], "within 0 .. 1"),
    (["collect", "--out", "d", "--minutes-per-span", "-1"], "greater than 0"),
    (["collect", "--out", "{dir}/d", "--plan", "/nonexistent.toml"], "file not found"),
    (["collect", "--out", "{dir}/d", "--plan", "{toml}"], "not valid TOML"),
    (["collect", "--out", "{dir}/d", "--plan", "{wind}"], "campaign"),
    (["train", "--data", "d", "--out", "m.morph", "--iterations", "0"], "1 or more"),
    (["evaluate", "--data", "/nonexistent"], "error"),
    (["bench", "plant", "--steps", "0"], "1 or more"),
    (["bench", "plant", "--json", "{dir}"], "is a directory"),
    (["scenario", "check", "{garbage}"], "not valid TOML"),
    (["scenario", "check", "no-such-scenario"], "no shipped scenario"),
    (["scenario", "fly", "paper", "--controller", "pid"], "unknown controller 'pid'"),
    (["scenario", "fly", "paper", "--seed", "-1"], "0 or more"),
    (["scenario", "fly", "paper", "--json", "{dir}"], "is a directory"),
    (["scenario", "parity", "paper", "--through", "x"], "unrecognized"),
    (["nosuchcommand"], "invalid choice"),
    ([], "required"),
]
PLANT_CASES = [
    (["run", "--sim", "foo"], "--sim"),
    (["run", "--sim", "udpin:127.0.0.1:{udp}"], "Address already in use"),
    (["run", "--speedup", "0"], "greater than 0"),
    (["run", "--speedup", "-2"], "greater than 0"),
    (["run", "--seed", "-1"], "0 or more"),
    (["run", "--config", "/nonexistent.toml"], "error"),
    (["run", "--config", "{toml}"], "error"),
    (["run", "--config", "{garbage}"], "error"),
    (["run", "--xi-fixed", "2"], "0 .. 1"),
    (["run", "--airspeed", "nan"], "finite"),
    (["run", "--airspeed", "-5"], "airspeed"),
    (["run", "--step", "0.5"], "step_s"),
    (["run", "--span-rate", "0"], "greater than 0"),
    (["run", "--spin-us", "-1"], "0 or more"),
    (["run", "--spin-us", "1e3"], "integer"),
    (["run", "--log", "truth.txt"], ".csv or .npz"),
    (["run", "--log", "{dir}"], "is a directory"),
    (["run", "--max-steps", "0"], "1 or more"),
    (["run", "--wind", "hurricane"], "unknown wind 'hurricane'; shipped: calm"),
    (["run", "--wind", "/nonexistent.toml"], "file not found"),
    (["run", "--wind", "{garbage}"], "not valid TOML"),
    (["run", "--wind", "{toml}"], "not valid TOML"),
    (["run", "--wind", "{wind}"], "finite"),
    (["run", "--wind", "{dir}"], "error"),
    (["wind-check", "--altitude", "-5"], "[0, 11000)"),
    (["wind-check", "--airspeed", "0"], "greater than 0"),
    (["wind-check", "--altitude", "nan"], "finite"),
    (["wind-check", "--severity", "extreme"], "invalid choice"),
    (["wind-check", "--steps", "100"], "too short"),
    (["wind-check", "--json", "{dir}"], "is a directory"),
    (["trim", "--airspeed", "5", "--altitude", "5000", "--xi", "0.2"], "no level-flight trim"),
    (["trim", "--airspeed", "abc", "--altitude", "5000", "--xi", "0.2"], "not a number"),
    (["trim", "--airspeed", "40", "--altitude", "5000", "--xi", "3"], "0 .. 1"),
    (["--airframe", "/nonexistent.toml", "trim", "--airspeed", "40", "--altitude", "5000", "--xi", "0.2"], "error"),
    (["--airframe", "{garbage}", "linearize", "--airspeed", "40", "--altitude", "5000", "--xi", "0.2"], "error"),
    (["fly"], "invalid choice"),
]
AUTOPILOT_RUNTIME = ["--no-default-gcs", "--gcs", "udpin:127.0.0.1:0", "--state-dir", "{dir}/state"]
AUTOPILOT_CASES = [
    (["--sim", "foo"], "--sim"),
    (["--sim", "udpout:127.0.0.1:0"], "1..65535"),
    (["--gcs", "bar"], "--gcs"),
    (["--no-default-gcs", "--gcs", "udpin:127.0.0.1:{udp}", "--state-dir", "{dir}/state"], "Address already in use"),
    (["--no-default-gcs", "--gcs", "tcpin:127.0.0.1:{tcp}", "--state-dir", "{dir}/state"], "Address already in use"),
    (["--no-default-gcs", "--state-dir", "{dir}/state"], "no GCS link"),
    (["--sysid", "0"], "1..255"),
    (["--sysid", "256"], "1..255"),
    (["--spin-us", "-5"], "0 or more"),
    (["--param", "LQR_Q_H=abc"], "NAME=VALUE"),
    (["--param", "LQR_Q_H"], "NAME=VALUE"),
    (["--param", "LQR_Q_H=nan"], "NAME=VALUE"),
    ([*AUTOPILOT_RUNTIME, "--param", "NO_SUCH_PARAM=1"], "NO_SUCH_PARAM"),
    ([*AUTOPILOT_RUNTIME, "--param", "LQR_XI=5"], "LQR_XI"),
    ([*AUTOPILOT_RUNTIME, "--airframe", "/nonexistent.toml"], "error"),
    ([*AUTOPILOT_RUNTIME, "--airframe", "{garbage}"], "error"),
    ([*AUTOPILOT_RUNTIME, "--model", "/nonexistent.morph"], "--model"),
    ([*AUTOPILOT_RUNTIME, "--model", "{truncated}"], "--model"),
    ([*AUTOPILOT_RUNTIME, "--model", "{garbage}"], "--model"),
    ([*AUTOPILOT_RUNTIME, "--model", "{absurd}"], "absurd weights"),
    ([*AUTOPILOT_RUNTIME, "--model", "{fewer}"], "fewer than the current model"),
    ([*AUTOPILOT_RUNTIME, "--model-key-file", "/nonexistent.key"], "No such file"),
    ([*AUTOPILOT_RUNTIME, "--flight-log", "log.txt"], ".csv or .npz"),
    ([*AUTOPILOT_RUNTIME, "--stats-json", "{dir}"], "is a directory"),
    (["--no-default-gcs", "--gcs", "udpin:127.0.0.1:0", "--state-dir", "{notdir}/state"], "error"),
    (["--zenoh-listen", "bad"], "not a zenoh endpoint"),
    (["--zenoh-connect", "tcp/127.0.0.1:99999"], "0..65535"),
    ([*AUTOPILOT_RUNTIME, "--zenoh-listen", "tcp/127.0.0.1:{tcp}"], "address already in use"),
    (
        [*AUTOPILOT_RUNTIME, "--zenoh-listen", "tcp/8.8.8.8:7447", "--allow-unsigned-models"],
        "cannot assign requested address",
    ),
    ([*AUTOPILOT_RUNTIME, "--zenoh-listen", "tcp/8.8.8.8:7447"], "beyond this machine"),
    ([*AUTOPILOT_RUNTIME, "--zenoh-config", "/nonexistent.json5"], "/nonexistent.json5"),
    ([*AUTOPILOT_RUNTIME, "--secure-gcs", "udpin:10.0.0.5:0"], "loopback"),
    ([*AUTOPILOT_RUNTIME, "--signing-key", "{garbage}"], "64 hexadecimal"),
    ([*AUTOPILOT_RUNTIME, "--controller", "nosuch"], "unknown controller 'nosuch'"),
    ([*AUTOPILOT_RUNTIME, "--controller", "no_such_module_x:Ctl"], "no module named"),
    ([*AUTOPILOT_RUNTIME, "--controller", "outside_controllers:NoCommand"], "lacks command"),
    ([*AUTOPILOT_RUNTIME, "--controller", "outside_controllers:RaisesOnBuild"], "refuses to be built"),
    ([*AUTOPILOT_RUNTIME, "--controller", "outside_controllers:makes_nothing"], "not a controller"),
]
LEARNER_CASES = [
    (["--sysid", "0"], "1..255"),
    (["--sysid", "x"], "not an integer"),
    (["--fleet", "--sysid", "2"], "not both"),
    (["--zenoh-connect", "bad"], "not a zenoh endpoint"),
    (["--zenoh-listen", "tcp/127.0.0.1:{tcp}"], "address already in use"),
    (["--zenoh-connect", "tcp/10.0.0.5:7447"], "beyond this machine"),
    (["--zenoh-config", "{garbage}", "--allow-unsigned-models"], "garbage.bin"),
    (["--model", "/nonexistent.morph"], "No such file"),
    (["--model", "{truncated}"], "--model"),
    (["--model", "{garbage}"], "--model"),
    (["--key-file", "/nonexistent.key"], "No such file"),
    (["--airframe", "{garbage}"], "error"),
    (["--data", "/nonexistent"], "error"),
    (["--adapt-every", "0"], "greater than 0"),
    (["--retrain-min-interval", "-1"], "0 or more"),
    (["--retrain-min-interval", "nan"], "finite"),
    (["--adapt-every", "nan"], "finite"),
    (["--retrain-every", "-1"], "0 or more"),
    (["--iterations", "0"], "1 or more"),
    (["--classifier-iterations", "-1"], "0 or more"),
    (["--buffer-dir", "{notdir}"], "error"),
]
TABLE = (
    [("morph-gcs", *c) for c in GCS_CASES]
    + [("sitl-plant", *c) for c in PLANT_CASES]
    + [("morph-autopilot", *c) for c in AUTOPILOT_CASES]
    + [("morph-learner", *c) for c in LEARNER_CASES]
)


def _call(module, argv) -> int:
    try:
        return module.main(argv)
    except SystemExit as exc:  # argparse's usage errors
        return exc.code if isinstance(exc.code, int) else 1


@pytest.mark.parametrize("prog,argv,fragment", TABLE, ids=[f"{p} {' '.join(a)}" for p, a, _ in TABLE])
def test_bad_input_is_one_line_and_a_non_zero_exit(prog, argv, fragment, files, capfd):
    argv = [a.format(**files) for a in argv]
    code = _call(PROGRAMS[prog], argv)
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code not in (0, None), f"{prog} {argv} exited 0"
    assert "Traceback" not in err and ".rs:" not in err, err
    assert len(lines) == 1, f"expected one line, got:\n{err}"
    assert lines[0].startswith(f"{prog}") and ": error:" in lines[0], lines[0]
    assert fragment.lower() in lines[0].lower(), lines[0]


def _parsers():
    for prog, module in PROGRAMS.items():
        yield prog, module._parser()


def _walk(parser: argparse.ArgumentParser, path: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield f"{path} {name}", "(the subcommand itself)", helps.get(name)
                yield from _walk(sub, f"{path} {name}")
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            continue
        yield path, "/".join(action.option_strings) or action.dest, action.help


def test_every_argument_and_positional_has_help():
    missing = [
        f"{where}: {name}"
        for prog, parser in _parsers()
        for where, name, text in _walk(parser, prog)
        if not text or text == argparse.SUPPRESS
    ]
    assert not missing, "arguments without help:\n" + "\n".join(missing)


@pytest.mark.parametrize("prog", sorted(PROGRAMS))
def test_version_comes_from_the_package(prog, capsys):
    assert _call(PROGRAMS[prog], ["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"{prog} {metadata.version('morph-sitl')}"


@pytest.mark.parametrize(
    "argv",
    [
        ["status"],
        ["watch", "--rate", "2"],
        ["params", "list"],
        ["mission", "clear"],
        ["arm"],
        ["disarm"],
        ["mode", "AUTO"],
        ["fly", "m.plan"],
        ["model", "current"],
        ["learner", "status"],
    ],
)
def test_connection_flags_work_before_and_after_the_subcommand(argv):
    vehicle = "model" not in argv and "learner" not in argv
    flags = ["--timeout", "3", "--sysid", "2"] + (["--connect", "udpout:127.0.0.1:14555"] if vehicle else [])
    before = gcs_cli._parser().parse_args([*flags, *argv])
    after = gcs_cli._parser().parse_args([*argv, *flags])
    default = gcs_cli._parser().parse_args(argv)
    for key in ("timeout", "sysid") + (("connect",) if vehicle else ()):
        assert getattr(before, key) == getattr(after, key) != getattr(default, key), key


@pytest.mark.process
@pytest.mark.parametrize(
    "argv",
    [
        [
            sys.executable,
            "-m",
            "autopilot.cli",
            "--no-default-gcs",
            "--gcs",
            "udpin:127.0.0.1:0",
            "--zenoh-listen",
            "tcp/127.0.0.1:{tcp}",
            "--state-dir",
            "{dir}/state",
        ],
        [sys.executable, "-m", "autopilot.learning.learner_node", "--zenoh-listen", "tcp/127.0.0.1:{tcp}"],
        [sys.executable, "-m", "gcs_tools.cli", "router", "--listen", "tcp/127.0.0.1:{tcp}"],
        [sys.executable, "-m", "gcs_tools.cli", "--connect", "udpin:127.0.0.1:99999", "status"],
        [sys.executable, "-m", "sitl_plant.cli", "run", "--sim", "udpin:127.0.0.1:{udp}"],
    ],
)
def test_the_installed_programs_print_one_line_for_a_taken_port(argv, files, tmp_path):
    """As a user runs them: zenoh's own logging or a Rust panic would show here, not in-process."""
    argv = [a.format(**files) for a in argv]
    done = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={**__import__("os").environ, RUN_DIR_ENV: str(tmp_path / "run")},
    )
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert done.returncode == 2 and len(lines) == 1 and ": error:" in lines[0], done.stderr
    assert ".rs:" not in done.stderr and "Traceback" not in done.stderr
