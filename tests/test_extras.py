"""torch and matplotlib are extras (``learning``, ``plots``): the vehicle, the plant and the ground tools
that neither learn nor plot run without them, and a command that needs one says so in one line. Each check
runs in child processes whose ``import torch`` or ``import matplotlib`` raises, as on an install without
the extras (ModuleNotFoundError naming the module)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from conftest import PATIENCE_S, patient

from morph_core.cliargs import run_guarded

BLOCKER = '''import sys


class _WithoutExtras:
    """``import torch`` / ``import matplotlib`` fail, as where the extras are not installed."""

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in ("torch", "matplotlib"):
            raise ModuleNotFoundError(f"{name} is an extra and not installed here", name=name)
        return None


sys.meta_path.insert(0, _WithoutExtras())
'''


@pytest.fixture
def without_extras(tmp_path, monkeypatch):
    """Every Python child started from here imports the blocker first (``sitecustomize`` on PYTHONPATH)."""
    (tmp_path / "sitecustomize.py").write_text(BLOCKER)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")])))
    return tmp_path


def run(*code_or_argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([*code_or_argv], capture_output=True, text=True, timeout=PATIENCE_S)


def test_the_blocker_blocks(without_extras):
    r = run(sys.executable, "-c", "import torch")
    assert r.returncode != 0 and "is an extra and not installed here" in r.stderr


@pytest.mark.parametrize("module", ["sitl_plant.cli", "autopilot.cli", "gcs_tools.cli"])
def test_the_console_scripts_import_neither(without_extras, module):
    r = run(
        sys.executable,
        "-c",
        f"import sys, {module}; print(sorted(m for m in sys.modules if m in ('torch', 'matplotlib')))",
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_a_ground_command_that_neither_learns_nor_plots_runs(without_extras):
    r = run(sys.executable, "-m", "gcs_tools.cli", "--connect", "udpin:127.0.0.1:0", "--timeout", "0.5", "status")
    assert r.returncode == 2 and "no heartbeat" in r.stderr, r.stderr  # the CLI's own answer, no ImportError
    assert "extra" not in r.stderr


@pytest.mark.process
def test_the_vehicle_and_the_plant_fly_without_them(without_extras):
    """A whole SITL (plant, autopilot with its model link on zenoh) armed and flown for 5 s of its time."""
    from gcs_tools import Sitl

    with Sitl() as s:
        patient(s)
        s.client.arm()
        assert s.client.recv("ATTITUDE", PATIENCE_S, cond=lambda m: m.time_boot_ms > 5_000) is not None
        assert s.autopilot.alive() and s.client.wait_heartbeat(PATIENCE_S).base_mode & 128


NEEDS_LEARNING = "needs the learning extra: pip install 'morph-sitl[learning]'"


@pytest.mark.parametrize(
    "argv, what",
    [
        (["autopilot.learning.learner_node"], "morph-learner"),  # checked at start, before zenoh
        (["gcs_tools.cli", "train", "--data", "DATA", "--out", "OUT"], "morph-gcs train"),  # checked first
        (["gcs_tools.cli", "evaluate", "--data", "DATA"], "morph-gcs evaluate"),  # the import, answered
    ],
    ids=["morph-learner", "train", "evaluate"],
)
def test_a_command_that_learns_says_it_needs_the_extra(without_extras, tmp_path, argv, what):
    argv = [str(tmp_path / a) if a in ("DATA", "OUT") else a for a in argv]
    r = run(sys.executable, "-m", *argv)
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [f"{what.split()[0]}: error: {what} {NEEDS_LEARNING}"], r.stderr
    assert not (tmp_path / "OUT").exists()


def test_only_an_extra_s_import_is_answered_as_a_missing_extra(capsys):
    def failing(exc):
        def fn(_args):
            raise exc

        return fn

    assert run_guarded("prog", failing(ModuleNotFoundError("no torch.nn", name="torch.nn")), None) == 2
    assert capsys.readouterr().err == f"prog: error: prog {NEEDS_LEARNING}\n"
    plots = ModuleNotFoundError("no matplotlib", name="matplotlib")
    assert run_guarded("prog", failing(plots), None, what="prog plot") == 2
    assert "prog plot needs the plots extra: pip install 'morph-sitl[plots]'" in capsys.readouterr().err
    # any other failed import is a bug of this product: exit 1, "unexpected"
    assert run_guarded("prog", failing(ModuleNotFoundError("no numpy", name="numpy")), None) == 1
    assert "unexpected ModuleNotFoundError" in capsys.readouterr().err
    assert run_guarded("prog", failing(ImportError("cannot import name x")), None) == 1


@pytest.mark.process
def test_the_sitl_starts_without_its_learner_and_says_why(without_extras, tmp_path):
    """``morph-gcs sitl`` flies plant and autopilot without the extra: the learner is left off, in one line."""
    argv = [sys.executable, "-m", "gcs_tools.cli", "sitl", "--sim-port", "0", "--no-default-gcs"]
    argv += ["--gcs", "udpin:127.0.0.1:0", "--zenoh-listen", "tcp/127.0.0.1:0", "--state-dir", str(tmp_path / "st")]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # ends when the stack is up ("Ctrl-C stops all") or the process is gone
            lines.append(line.rstrip())
            if "Ctrl-C stops all" in line:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(PATIENCE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert f"sitl: no learner: morph-learner {NEEDS_LEARNING}" in lines, lines
    assert "sitl: learner off" in lines and lines[-1].endswith("Ctrl-C stops all"), lines
