"""Shared fixtures: the truth airframe, plant processes and whole SITLs on free loopback ports."""

from __future__ import annotations

import time

import pytest

from gcs_tools.sitl.launch import PlantProcess
from morph_core.airframe import load_airframe
from sitl_plant import DEFAULT_AIRFRAME, data_path

# A deadline that only ends a hang: what a process test waits for must come, however loaded the machine
# (the suite runs its tests side by side under pytest-xdist, beside other jobs). Never a speed check.
PATIENCE_S = 180.0


def eventually(predicate, timeout_s: float = PATIENCE_S, poll_s: float = 0.05) -> bool:
    """Whether ``predicate()`` becomes true before ``timeout_s`` (wall seconds) run out."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def alive(pid: int) -> bool:
    """Whether a process runs (a zombie, waiting for its parent to reap it, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.fixture(autouse=True)
def own_run_dir(tmp_path, monkeypatch):
    """Each test its own run directory: a ``morph-gcs sitl`` of one test (pytest-xdist runs several at
    once) is never found by another's ``morph-gcs`` looking for a vehicle."""
    from morph_core.runfile import RUN_DIR_ENV

    monkeypatch.setenv(RUN_DIR_ENV, str(tmp_path / "run"))


@pytest.fixture(scope="session")
def airframe():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture
def plant_process():
    started: list[PlantProcess] = []

    def start(*args: str) -> PlantProcess:
        p = PlantProcess(*args)
        started.append(p)
        return p

    yield start
    for p in started:
        if p.proc.returncode is None:
            p.stop()


def patient(sitl) -> None:
    """The client of a test's SITL waits on what it expects and never calls the vehicle lost: a loaded
    machine can hold the vehicle's telemetry for seconds. Loss detection has tests of its own
    (tests/test_client_truthful.py), on clients of their own."""
    if sitl.client is not None:
        sitl.client.lost_after_s = None


@pytest.fixture
def sitl():
    """``sitl(*autopilot_args, plant_args=(), connect=True)``: a :class:`gcs_tools.Sitl` (plant, autopilot and,
    unless ``connect=False``, a connected client)."""
    from gcs_tools import Sitl

    made = []

    def start(*autopilot_args, plant_args=(), connect=True):
        s = Sitl(autopilot_args=list(autopilot_args), plant_args=list(plant_args), connect=connect)
        made.append(s)
        patient(s)
        return s

    yield start
    for s in made:
        s.stop()
