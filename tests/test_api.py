"""The Python API: the README's example as written, the scenario against the benchmark's flight,
and every process stopped when the block ends, also on an exception."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import alive

from gcs_tools import Sitl
from morph_core.errors import MorphError

pytestmark = pytest.mark.process
README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    text = README.read_text()
    section = text[text.index("\n## Python API") :]
    section = section[: section.index("\n## ", 1)]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert blocks, "README's Python API section has no python block"
    return blocks[0]


@pytest.mark.slow
def test_the_readme_example_runs_as_written(tmp_path):
    code = readme_example()
    assert 5 <= len(code.strip().splitlines()) <= 12, "the README promises a short example"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    cost = float(re.search(r"J = (\d+)", out).group(1))
    assert 0 < cost < 4911, out  # better than fixed-span LQR's, as the benchmark says
    assert "missing []" in out and "reached [1, 2, 3, 4, 5, 6]" in out, out
    assert re.search(r"final altitude 50[45]\d\.\d m", out), out  # the demo mission ends at 5050 m
    assert list(tmp_path.iterdir()) == [], "the example left files behind"


@pytest.mark.slow
def test_the_scenario_is_the_benchmark_flight(tmp_path):
    """Lockstep: the API's scenario and the benchmark's are the same flight, so J agrees to rounding."""
    from gcs_tools.bench import paper

    bench = paper.fly_mavlink("lqr_fixed_span", "none")
    expected = paper.cost(bench["columns"], bench["trim"])
    with Sitl(controller="lqr_fixed_span") as sitl:
        result = sitl.fly_scenario()
        assert sitl.client.param_get("ERR_MAX_ALT").value == 10.0  # clipping back on afterwards
    assert result.cost == pytest.approx(expected["cost"], rel=1e-12)
    assert result.settle_time_s == expected["settle_time_s"]
    rows = len(result.truth["time_s"])
    np.testing.assert_array_equal(result.truth["alt_m"], bench["columns"]["alt_m"][:rows])
    assert result.truth["time_s"][-1] == pytest.approx(60.0)


def test_an_exception_in_the_block_stops_everything_and_keeps_the_truth():
    pids = []
    with pytest.raises(RuntimeError, match="a script's own bug"), Sitl(learner=True) as sitl:
        pids = [c.proc.pid for c in sitl.stack.children]
        assert len(pids) == 3
        sitl.client.set_mode("GUIDED")
        sitl.client.arm()
        sitl.client.recv("ATTITUDE", 5.0)
        with pytest.raises(MorphError, match="starts from x_n"):
            sitl.fly_scenario()  # it has flown already
        raise RuntimeError("a script's own bug")
    assert not any(alive(pid) for pid in pids), "a SITL process outlived the block"
    truth = sitl.truth()
    assert len(truth["time_s"]) > 1 and np.isfinite(truth["alt_m"]).all()
    assert sitl.client is None and not sitl.directory.exists()
    # what needs the processes says so, not an AttributeError on None
    with pytest.raises(MorphError, match="has stopped"):
        sitl.guided_to(20.0, 100.0)
    with pytest.raises(MorphError, match="has stopped"):
        _ = sitl.state_dir


def test_a_signed_sitl_signs_both_ends(tmp_path):
    from morph_core.signing import signature_ok, write_key_file

    key = bytes(range(1, 33))
    write_key_file(tmp_path / "gcs.key", key)
    with Sitl(sysid=3, signing_key_file=tmp_path / "gcs.key") as sitl:
        hb = sitl.client.wait_heartbeat(5.0)
        assert hb.get_srcSystem() == 3 and signature_ok(key, hb.get_msgbuf()), "the vehicle signs with the key"
        assert sitl.client.param_set("LQR_Q_H", 300.0).value == 300.0, "the client's signed frames are taken"
