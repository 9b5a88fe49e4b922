"""The processes that fly start with one BLAS/OpenMP thread (``morph_core.threads``, ``.environment``)."""

import os
from pathlib import Path

import pytest

from morph_core.threads import ONE_THREAD_ENV, one_thread_env


def test_one_thread_where_the_environment_names_no_count():
    env = one_thread_env({"PATH": "/bin", "OPENBLAS_NUM_THREADS": "3"})
    assert env["PATH"] == "/bin"
    assert env["OPENBLAS_NUM_THREADS"] == "3"  # the caller's choice stays
    assert env["OMP_NUM_THREADS"] == "1" and env["MKL_NUM_THREADS"] == "1"
    assert set(ONE_THREAD_ENV) <= set(one_thread_env({}))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="reads /proc (Linux)")
def test_the_plant_starts_with_one_blas_thread(monkeypatch):
    from gcs_tools.sitl.launch import PlantProcess

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with PlantProcess() as plant:
        raw = Path(f"/proc/{plant.proc.pid}/environ").read_text()
    environ = dict(item.split("=", 1) for item in raw.split("\0") if "=" in item)
    # (its own threads, such as the kernels' loading, make a thread count no test of this: a campaign worker's
    # is, in tests/test_campaign.py)
    assert environ["OPENBLAS_NUM_THREADS"] == "1" and environ["OMP_NUM_THREADS"] == "1"


def test_an_environment_for_a_while_and_as_it_was_after(monkeypatch):
    from morph_core.environment import environment

    monkeypatch.setenv("MORPH_TEST_KEPT", "before")
    monkeypatch.delenv("MORPH_TEST_NEW", raising=False)
    with pytest.raises(RuntimeError), environment({"MORPH_TEST_KEPT": "inside", "MORPH_TEST_NEW": "x"}):
        assert os.environ["MORPH_TEST_KEPT"] == "inside" and os.environ["MORPH_TEST_NEW"] == "x"
        raise RuntimeError  # an error inside restores it too
    assert os.environ["MORPH_TEST_KEPT"] == "before" and "MORPH_TEST_NEW" not in os.environ
