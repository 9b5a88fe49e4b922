"""torch and matplotlib are extras (``learning``, ``plots``): the vehicle, the plant and the ground tools
that neither learn nor plot run without them. Each check runs in child processes whose ``import torch``
or ``import matplotlib`` raises, as on an install without the extras."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import PATIENCE_S, patient

BLOCKER = '''import sys


class _WithoutExtras:
    """``import torch`` / ``import matplotlib`` fail, as where the extras are not installed."""

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in ("torch", "matplotlib"):
            raise ImportError(f"{name} is an extra and not installed here")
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
