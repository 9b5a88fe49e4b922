"""Every script in examples/ runs, and the outside controller flies the same J in process and through MAVLink."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SECONDS = "15"


def run(script: str, *args: str) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], cwd=ROOT, capture_output=True, text=True, timeout=240
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_every_example_script_has_a_test():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py") if p.name != "pid_controller.py")
    assert scripts == ["fly_in_process.py", "fly_sitl.py"]


@pytest.mark.slow
@pytest.mark.process
def test_the_outside_controller_flies_the_same_in_process_and_through_the_sitl():
    table = run("fly_in_process.py", "--seconds", SECONDS)
    rows = dict(re.findall(r"^\| (\w+) \| (\d+) \|", table, re.M))
    assert set(rows) == {"cascaded_pd", "lqr_span_input"}
    line = run("fly_sitl.py", "--seconds", SECONDS)
    j_mavlink = float(re.search(r"J over 15 s = (\d+)", line).group(1))
    # the same plant, controller and scenario: only the sim link's timing stands between them
    assert j_mavlink == pytest.approx(float(rows["cascaded_pd"]), rel=0.005)
