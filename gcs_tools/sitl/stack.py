"""Start the whole SITL as children and stop it together: one vehicle (``SitlStack``) or several (``Fleet``)."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from autopilot.controllers import resolve
from morph_core.spinwait import DEFAULT_BUDGET_US

from .launch import RELAY, AutopilotProcess, Child, LearnerProcess, PlantProcess, RouterProcess, stop_all
from .ports import VehiclePorts, client_url


def controller_args(spec: str) -> list[str]:
    """The autopilot's flags that fly controller ``spec`` (a built-in name, an entry point, module:Class or
    FILE.py:Class), resolved here first so a bad spec is an error before any child starts."""
    return ["--controller", resolve(spec).spec]


@dataclass(frozen=True)
class Security:
    """What secures the vehicles a SITL starts: MAVLink signing of their GCS links, and the learning loop's
    shared key, initial model and zenoh session configs. Each field is one flag of the children."""

    signing_key_file: Path | None = None  # autopilot --signing-key: sign and check every GCS frame
    no_signing: bool = False  # autopilot --no-signing
    model_key_file: Path | None = None  # autopilot --model-key-file, learner --key-file
    model: Path | None = None  # autopilot and learner --model (signed, with a model key)
    zenoh_config: Path | None = None  # the autopilots' --zenoh-config (a secured router's client file)
    learner_zenoh_config: Path | None = None  # the learner's --zenoh-config (default: zenoh_config)
    allow_unsigned_models: bool = False  # autopilot and learner --allow-unsigned-models

    def autopilot_args(self) -> list[str]:
        return [
            *_flag("--signing-key", self.signing_key_file),
            *(["--no-signing"] if self.no_signing else []),
            *_flag("--model-key-file", self.model_key_file),
            *_flag("--model", self.model),
            *_flag("--zenoh-config", self.zenoh_config),
            *self._unsigned(),
        ]

    def learner_args(self) -> list[str]:
        return [
            *_flag("--key-file", self.model_key_file),
            *_flag("--model", self.model),
            *_flag("--zenoh-config", self.learner_config),
            *self._unsigned(),
        ]

    @property
    def learner_config(self) -> Path | None:
        return self.learner_zenoh_config if self.learner_zenoh_config is not None else self.zenoh_config

    def _unsigned(self) -> list[str]:
        return ["--allow-unsigned-models"] if self.allow_unsigned_models else []


def _flag(name: str, value) -> list[str]:
    return [] if value is None else [name, str(value)]


class SitlStack:
    """Plant, autopilot and optionally the learner; ``stop()`` ends all, ``dead()`` names a child that exited.

    ``sysid`` sets the vehicle's MAVLink system id (and zenoh prefix) and the
    learner's; ``zenoh_listen`` the autopilot's zenoh endpoint (default a free
    loopback port; none with ``security.zenoh_config``, whose router both
    the autopilot and the learner join); ``security`` the signing key, the
    loop's key and model and the zenoh configs of both. ``quiet``: the children's
    stderr is kept (a child that fails to start is reported with its own line),
    else passed through.
    """

    def __init__(
        self,
        *,
        sim_port: int = 14560,
        speedup: float | None = None,
        seed: int = 0,
        gcs: Sequence[str] = (),
        default_gcs: bool = True,
        controller: str | None = None,
        state_dir: Path | None = None,
        plant_args: Sequence[str] = (),
        autopilot_args: Sequence[str] = (),
        learner: bool = False,
        learner_args: Sequence[str] = (),
        quiet: bool = True,
        sysid: int | None = None,
        zenoh_listen: str | None = None,
        security: Security = Security(),
    ):
        self._tmp = None
        if state_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="morph-sitl-")
            state_dir = Path(self._tmp.name)
        self.state_dir = Path(state_dir)
        self.sysid = 1 if sysid is None else sysid
        stderr = subprocess.PIPE if quiet else RELAY
        p_args = ["--seed", str(seed), *plant_args]
        if speedup is not None:
            p_args += ["--speedup", str(speedup)]
        self.learner: LearnerProcess | None = None
        a_args = [] if default_gcs else ["--no-default-gcs"]
        for url in gcs:
            a_args += ["--gcs", url]
        if controller is not None:
            a_args += controller_args(controller)
        if sysid is not None:
            a_args += ["--sysid", str(sysid)]
        if zenoh_listen is not None and security.zenoh_config is None:
            a_args += ["--zenoh-listen", zenoh_listen]
        a_args += security.autopilot_args()
        self._stderr, self._autopilot_args, self._extra_args = stderr, a_args, list(autopilot_args)
        # plant and autopilot are set once both started (never None after __init__); a failure stops
        # what did start
        plant: PlantProcess | None = None
        autopilot: AutopilotProcess | None = None
        try:
            plant = PlantProcess(*p_args, sim=f"udpin:127.0.0.1:{sim_port}", stderr=stderr)
            autopilot = AutopilotProcess(plant.port, self.state_dir, *a_args, *autopilot_args, stderr=stderr)
            if learner:
                sys_args = ["--sysid", str(sysid)] if sysid is not None else []
                where = None if security.learner_config is not None else autopilot.zenoh_locators
                self.learner = LearnerProcess(where, *sys_args, *security.learner_args(), *learner_args, stderr=stderr)
        except BaseException:
            self._stop(self.learner, autopilot, plant)
            raise
        self.plant: PlantProcess = plant
        self.autopilot: AutopilotProcess = autopilot

    @property
    def children(self):
        return [c for c in (self.plant, self.autopilot, self.learner) if c is not None]

    def restart_autopilot(self, autopilot_args: list[str] | None = None) -> None:
        """Stop the autopilot and start it again on the same plant and state directory, with the flags it had
        (``autopilot_args``: these instead of the extra ones given at start)."""
        self.autopilot.stop()
        if autopilot_args is not None:
            self._extra_args = list(autopilot_args)
        self.autopilot = AutopilotProcess(
            self.plant.port, self.state_dir, *self._autopilot_args, *self._extra_args, stderr=self._stderr
        )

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
        self._stop(self.learner, self.autopilot, self.plant)

    def _stop(self, *children: Child | None) -> None:
        for child in children:
            if child is not None:
                child.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> SitlStack:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def per_vehicle_path(path: Path | None, sysid: int, many: bool) -> Path | None:
    """A log path for one vehicle: ``flight.tlog`` stays as given for one vehicle, ``flight-2.tlog`` in a fleet."""
    if path is None or not many:
        return path
    return path.with_name(f"{path.stem}-{sysid}{path.suffix}")


def fleet_spin_us(vehicles: int, cpus: int | None = None) -> int:
    """The lockstep poll budget for ``vehicles`` vehicles on this machine: the processes' default while
    each of the 2 per vehicle can have a core, else 0 (sleep at once: polling would take the cores the
    other vehicles need)."""
    cpus = (os.cpu_count() or 1) if cpus is None else cpus
    return DEFAULT_BUDGET_US if 2 * vehicles <= cpus else 0


class Fleet:
    """Several vehicles on one machine, each a plant and an autopilot, with one learner for all.

    With more than one vehicle (and no ``zenoh_connect``), a zenoh router is
    started and every autopilot and the learner join it; the learner then
    serves the whole fleet (``morph-learner --fleet``). Vehicle k's plant is
    seeded ``seed + k``. ``tlog``, ``truth_log`` and ``flight_log`` name one
    file per vehicle (``-<sysid>`` before the suffix when there are several).
    ``security`` applies to every vehicle and the learner; with its
    ``zenoh_config`` they all join that config's router and none is started.
    """

    def __init__(
        self,
        vehicles: list[VehiclePorts],
        *,
        speedup: float | None = None,
        seed: int = 0,
        controller: str | None = None,
        state_dir: Path | None = None,
        learner: bool = True,
        learner_args: Sequence[str] = (),
        zenoh_connect: Sequence[str] = (),
        router_listen: str = "tcp/127.0.0.1:0",
        plant_args: Sequence[str] = (),
        autopilot_args: Sequence[str] = (),
        tlog: Path | None = None,
        truth_log: Path | None = None,
        flight_log: Path | None = None,
        quiet: bool = True,
        security: Security = Security(),
        spin_us: int | None = None,
    ):
        self.ports = list(vehicles)
        many = len(self.ports) > 1
        # lockstep: both processes of a vehicle poll for the other's datagram while every process can have
        # a core of its own (morph_core.spinwait); more vehicles than that sleep at once, unless told
        spin_us = fleet_spin_us(len(self.ports)) if spin_us is None else spin_us
        spin = ["--spin-us", str(spin_us)]
        self._tmp = None
        if state_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="morph-sitl-")
            state_dir = Path(self._tmp.name)
        self.state_dir = Path(state_dir)
        self.router: RouterProcess | None = None
        self.stacks: list[SitlStack] = []
        self.learner: LearnerProcess | None = None
        self.logs: list[dict] = []
        stderr = subprocess.PIPE if quiet else RELAY
        try:
            connect = list(zenoh_connect)
            if many and not connect and security.zenoh_config is None:
                self.router = RouterProcess(router_listen, stderr=stderr)
                connect = [self.router.endpoint]
            joins = [a for endpoint in connect for a in ("--zenoh-connect", endpoint)]
            for k, p in enumerate(self.ports):
                logs = {
                    "tlog": per_vehicle_path(tlog, p.sysid, many),
                    "truth_log": per_vehicle_path(truth_log, p.sysid, many),
                    "flight_log": per_vehicle_path(flight_log, p.sysid, many),
                }
                self.logs.append(logs)
                p_args = [*spin, *plant_args] + (["--log", str(logs["truth_log"])] if logs["truth_log"] else [])
                a_args = [*spin, *joins, *(a for url in p.secure_gcs for a in ("--secure-gcs", url)), *autopilot_args]
                for flag, key in (("--tlog", "tlog"), ("--flight-log", "flight_log")):
                    if logs[key]:
                        a_args += [flag, str(logs[key])]
                self.stacks.append(
                    SitlStack(
                        sim_port=p.sim_port,
                        speedup=speedup,
                        seed=seed + k,
                        gcs=list(p.gcs),
                        default_gcs=False,
                        controller=controller,
                        state_dir=self.state_dir / f"vehicle{p.sysid}" if many else self.state_dir,
                        plant_args=p_args,
                        autopilot_args=a_args,
                        quiet=quiet,
                        sysid=p.sysid,
                        zenoh_listen=p.zenoh_listen,
                        security=security,
                    )
                )
            if learner:
                serve = ["--fleet"] if many else ["--sysid", str(self.ports[0].sysid)]
                where: list[str] | None = connect or self.stacks[0].autopilot.zenoh_locators
                if security.learner_config is not None:
                    where = connect or None  # the config's own router
                self.learner = LearnerProcess(where, *serve, *security.learner_args(), *learner_args, stderr=stderr)
        except BaseException:
            self.stop()
            raise

    def client_urls(self) -> list[str | None]:
        """How ``morph-gcs`` (or a GcsClient) reaches each vehicle."""
        return [client_url(s.autopilot.gcs_links, p.scripts_output) for s, p in zip(self.stacks, self.ports)]

    def describe(self) -> list[dict]:
        """The vehicles as the run file records them."""
        out = []
        for s, p, client, logs in zip(self.stacks, self.ports, self.client_urls(), self.logs):
            out.append(
                {
                    "instance": p.instance,
                    "sysid": p.sysid,
                    "sim": s.plant.endpoint,
                    "client": client,
                    "gcs": [list(link) for link in s.autopilot.gcs_links],
                    "zenoh": list(s.autopilot.zenoh_locators),
                    "state_dir": str(s.state_dir),
                    **{k: (str(v) if v else None) for k, v in logs.items()},
                }
            )
        return out

    def dead(self) -> str | None:
        many = len(self.stacks) > 1
        for stack in self.stacks:
            why = stack.dead()
            if why:
                return f"vehicle {stack.sysid}: {why}" if many else why
        for child in (self.router, self.learner):
            if child is not None and not child.alive():
                return f"{child.name} exited with code {child.proc.returncode}"
        return None

    def stop(self) -> None:
        stop_all([self.learner])
        stop_all([s.autopilot for s in self.stacks])
        stop_all([s.plant for s in self.stacks] + [self.router])
        for s in self.stacks:
            s.stop()  # already stopped: cleans up its own temp dir, if any
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
