"""Start the whole SITL (plant, autopilot, learner) as children, and stop them together."""
from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path

from autopilot.params import CONTROLLERS

from .launch import AutopilotProcess, ChildError, LearnerProcess, PlantProcess


def controller_param(name: str) -> str:
    if name not in CONTROLLERS:
        raise ChildError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
    return f"CTRL_TYPE={CONTROLLERS.index(name)}"


class SitlStack:
    """Plant, autopilot and optionally the learner; ``stop()`` ends all, ``dead()`` names a child that exited."""

    def __init__(self, *, sim_port: int = 14560, speedup: float | None = None, seed: int = 0,
                 gcs: list[str] = (), default_gcs: bool = True, controller: str | None = None,
                 state_dir: Path | None = None, plant_args: list[str] = (), autopilot_args: list[str] = (),
                 learner: bool = False, learner_args: list[str] = (), quiet: bool = True):
        self._tmp = None
        if state_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="morph-sitl-")
            state_dir = Path(self._tmp.name)
        self.state_dir = Path(state_dir)
        stderr = subprocess.DEVNULL if quiet else None
        p_args = ["--seed", str(seed), *plant_args]
        if speedup is not None:
            p_args += ["--speedup", str(speedup)]
        self.plant = PlantProcess(*p_args, sim=f"udpin:127.0.0.1:{sim_port}", stderr=stderr)
        a_args = [] if default_gcs else ["--no-default-gcs"]
        for url in gcs:
            a_args += ["--gcs", url]
        if controller is not None:
            a_args += ["--param", controller_param(controller)]
        try:
            self.autopilot = AutopilotProcess(self.plant.port, self.state_dir, *a_args, *autopilot_args,
                                              stderr=stderr)
        except ChildError:
            self.plant.stop()
            raise
        self.learner = None
        if learner:
            try:
                self.learner = LearnerProcess(self.autopilot.zenoh_locators, *learner_args, stderr=stderr)
            except ChildError:
                self.autopilot.stop()
                self.plant.stop()
                raise

    @property
    def children(self):
        return [c for c in (self.plant, self.autopilot, self.learner) if c is not None]

    def dead(self) -> str | None:
        for child in self.children:
            if not child.alive():
                return f"{child.name} exited with code {child.proc.returncode}"
        return None

    def wait(self, poll_s: float = 0.2) -> str:
        """Block until a child dies; return which."""
        while True:
            why = self.dead()
            if why:
                return why
            time.sleep(poll_s)

    def stop(self) -> None:
        if self.learner is not None:
            self.learner.stop()
        self.autopilot.stop()
        self.plant.stop()
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self) -> "SitlStack":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
