"""Shared fixtures: the truth airframe and plant processes on free loopback ports."""
from __future__ import annotations

import pytest

from gcs_tools.launch import PlantProcess
from morph_core.airframe import load_airframe
from sitl_plant import DEFAULT_AIRFRAME, data_path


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

