"""Shared fixtures: the truth airframe and plant processes on free loopback ports."""
from __future__ import annotations

import pytest

from gcs_tools.sitl.launch import PlantProcess
from morph_core.airframe import load_airframe
from sitl_plant import DEFAULT_AIRFRAME, data_path


def alive(pid: int) -> bool:
    """Whether a process runs (a zombie, waiting for its parent to reap it, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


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



class Sitl:
    """A plant and an autopilot on free loopback ports, with a GcsClient connected."""

    def __init__(self, state_dir, *autopilot_args, plant_args=(), connect: bool = True):
        from gcs_tools.client.gcs_client import GcsClient
        from gcs_tools.sitl.launch import AutopilotProcess
        self.state_dir = state_dir
        self.plant = PlantProcess(*plant_args)
        self.gcs = GcsClient("udpin:127.0.0.1:0") if connect else None
        extra = ["--gcs", f"udpout:127.0.0.1:{self.gcs.local_port}"] if connect else []
        self.autopilot_args = ["--no-default-gcs", *extra, *autopilot_args]
        self.autopilot = AutopilotProcess(self.plant.port, state_dir, *self.autopilot_args)
        if connect:
            self.gcs.wait_ready(5.0)

    def restart_autopilot(self):
        from gcs_tools.sitl.launch import AutopilotProcess
        self.autopilot.stop()
        self.autopilot = AutopilotProcess(self.plant.port, self.state_dir, *self.autopilot_args)

    def close(self):
        if self.gcs is not None:
            self.gcs.close()
        self.autopilot.stop()
        self.plant.stop()


@pytest.fixture
def sitl(tmp_path):
    made = []

    def start(*autopilot_args, plant_args=(), connect=True):
        s = Sitl(tmp_path / f"state{len(made)}", *autopilot_args, plant_args=plant_args, connect=connect)
        made.append(s)
        return s

    yield start
    for s in made:
        s.close()
