"""The SITL from Python: one ``with`` block starts a plant and an autopilot and hands back a client.

    from gcs_tools import Sitl
    with Sitl(controller="lqr_span_input") as sitl:
        result = sitl.fly_scenario()          # the paper's scenario from x_n(0)
        summary = sitl.fly_mission("mission.waypoints")
    truth = sitl.truth()                      # the plant's truth log as numpy arrays

Everything runs on free loopback ports in a temporary directory, so several
``Sitl`` objects (and tests) never collide; leaving the block stops every
process, also on an exception, and keeps the truth log in memory.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from morph_core.errors import MorphError
from morph_core.mission_item import MissionItem
from sitl_plant.recorder import ALL_COLUMNS, truth_columns_from_csv

from .client.fly import FlightSummary, fly_mission
from .client.gcs_client import LOST_AFTER_S, GcsClient, GcsError
from .sitl.launch import AutopilotProcess, LearnerProcess, PlantProcess
from .sitl.stack import Security, SitlStack

READY_TIMEOUT_S = 15.0
STALL_S = 15.0


@dataclass(frozen=True)
class ScenarioResult:
    """A scenario as flown on a :class:`Sitl`: the cost J of DESIGN section 7, every metric of the one
    extractor (docs/metrics.md), and the truth they were computed on."""

    controller: str
    seconds: float
    cost: float  # J over [0, seconds], the benchmark's weights
    settle_time_s: float | None  # within 0.5 m/s and 1 m from then on (None: never)
    final_error: dict  # airspeed_m_s, alt_m
    truth: dict[str, np.ndarray]  # truth-log columns over [0, seconds]
    metrics: dict  # gcs_tools.scenarios.metrics.extract: J, J_total, limits, failure


def read_truth_rows(path: Path) -> dict[str, np.ndarray]:
    """The complete rows of a truth CSV that the plant is still writing (a partial last line is left out)."""
    data = path.read_bytes() if path.exists() else b""
    complete = data[: data.rfind(b"\n") + 1]
    if not complete:
        return {c: np.zeros(0) for c in ALL_COLUMNS}
    return truth_columns_from_csv(complete, str(path))


class Sitl:
    """A plant, an autopilot (and optionally the learner) as children, with a connected :class:`GcsClient`.

    ``controller``: a controller spec (default: the vehicle's CTRL_TYPE): a built-in name, an installed
    ``morph_sitl.controllers`` entry point, ``module:Class`` or ``FILE.py:Class`` (docs/controllers-api.md);
    ``params``: parameters set at start; ``seed``: the plant's noise seed;
    ``speedup``: real time at that factor (default lockstep); ``learner``:
    also start morph-learner (with ``learner_args``); ``ground_stations``: also
    send to 14550/14540 (QGroundControl, MAVProxy); ``plant_args``/``autopilot_args``:
    more flags of ``sitl-plant run`` / ``morph-autopilot``; ``signing_key_file``:
    the autopilot signs and checks every MAVLink frame with this key, and so
    does the client; ``truth_log``: where the plant writes its truth log (.csv,
    kept after the block; default a temporary file); ``connect=False``: no
    client (``client`` is None), the autopilot has only the GCS links of
    ``autopilot_args``. ``plant``, ``autopilot`` and ``learner`` are the child
    processes, ``state_dir`` the autopilot's.
    """

    def __init__(
        self,
        *,
        controller: str | None = None,
        params: dict[str, float] | None = None,
        seed: int = 0,
        speedup: float | None = None,
        learner: bool = False,
        learner_args: Sequence[str] = (),
        sysid: int = 1,
        ground_stations: bool = False,
        plant_args: Sequence[str] = (),
        autopilot_args: Sequence[str] = (),
        signing_key_file: str | Path | None = None,
        truth_log: str | Path | None = None,
        connect: bool = True,
    ):
        tmp = tempfile.TemporaryDirectory(prefix="morph-api-")
        self._tmp: tempfile.TemporaryDirectory[str] | None = tmp
        self.directory = Path(tmp.name)
        self.truth_path = Path(truth_log) if truth_log is not None else self.directory / "truth.csv"
        self.controller = controller
        self._final_truth: dict[str, np.ndarray] | None = None
        self.stack: SitlStack | None = None
        self.client: GcsClient | None = None
        try:
            key = None
            if signing_key_file is not None:
                from morph_core.signing import read_key_file

                signing_key_file = Path(signing_key_file)
                key = read_key_file(signing_key_file)
            # a client that knows when the vehicle is gone: any wait raises VehicleLost then
            gcs = []
            if connect:
                self.client = GcsClient(
                    "udpin:127.0.0.1:0", target_system=sysid, signing_key=key, lost_after_s=LOST_AFTER_S
                )
                gcs = [f"udpout:127.0.0.1:{self.client.local_port}"]
            a_args = [a for name, value in (params or {}).items() for a in ("--param", f"{name}={value}")]
            self.stack = SitlStack(
                sim_port=0,
                speedup=speedup,
                seed=seed,
                controller=controller,
                gcs=gcs,
                default_gcs=ground_stations,
                state_dir=self.directory / "state",
                learner=learner,
                learner_args=learner_args,
                sysid=sysid,
                plant_args=["--log", str(self.truth_path), *plant_args],
                autopilot_args=[*a_args, *autopilot_args],
                security=Security(signing_key_file=signing_key_file),
            )
            if self.client is not None:
                self.client.wait_ready(READY_TIMEOUT_S)
        except BaseException:
            self.stop()
            raise

    # --- the processes, and the flight --------------------------------------------------
    @property
    def plant(self) -> PlantProcess:
        return self._running().plant

    @property
    def autopilot(self) -> AutopilotProcess:
        return self._running().autopilot

    @property
    def learner(self) -> LearnerProcess | None:
        return self._running().learner

    @property
    def state_dir(self) -> Path:
        return self._running().state_dir

    def _running(self) -> SitlStack:
        """The processes, or an error once the block has ended (``stop()``)."""
        if self.stack is None:
            raise MorphError("this Sitl has stopped: its processes ended with its block")
        return self.stack

    def _gcs(self) -> GcsClient:
        """The client, or an error saying why there is none."""
        if self.client is None:
            why = "has stopped" if self.stack is None else "was made with connect=False"
            raise MorphError(f"this Sitl has no client: it {why}")
        return self.client

    def restart_autopilot(self, autopilot_args: list[str] | None = None) -> None:
        """A new autopilot process on the same plant and state directory (``autopilot_args``: these extra
        flags instead of the ones given at start); the client waits until it is heard."""
        self._running().restart_autopilot(autopilot_args)
        if self.client is not None:
            self.client.wait_ready(READY_TIMEOUT_S)

    def guided_to(self, airspeed_m_s: float, alt_m: float) -> None:
        """GUIDED at this target (DO_CHANGE_SPEED, DO_CHANGE_ALTITUDE), then armed: the flight starts."""
        g = self._gcs()
        g.set_mode("GUIDED")
        g.command(M.MAV_CMD_DO_CHANGE_SPEED, 0, airspeed_m_s)
        g.command(M.MAV_CMD_DO_CHANGE_ALTITUDE, alt_m)
        g.arm()

    def wait_plant_exit(self, poll_s: float = 0.05) -> None:
        """Until the plant has exited (``--max-steps``), the client's messages taken meanwhile."""
        g = self._gcs()
        while self.plant.alive():
            g.recv(None, poll_s)

    def truth(self) -> dict[str, np.ndarray]:
        """The plant's truth log so far (after the block: all of it), one array per column."""
        if self._final_truth is not None:
            return self._final_truth
        return read_truth_rows(self.truth_path)

    def fly_mission(
        self, mission: str | Path | list[MissionItem], timeout_s: float = 600.0, log=lambda line: None
    ) -> FlightSummary:
        """Upload ``mission`` (a file or items), fly it in AUTO from item 1, and summarize; a refused upload
        raises GcsRefused with the vehicle's reason, a flight that cannot complete (the vehicle lost, a target
        refused) says why in ``summary.failure``."""
        from .client.missionfile import load_mission

        items = load_mission(mission) if isinstance(mission, (str, Path)) else list(mission)
        return fly_mission(self._gcs(), items, timeout_s=timeout_s, log=log)

    def fly_scenario(self, seconds: float | None = None, scenario="paper") -> ScenarioResult:
        """Fly a scenario on this SITL: its targets as the timed mission of :func:`gcs_tools.scenarios.fly`,
        in AUTO, with its reference (error clipping) and vehicle parameters, ``seconds`` long (default its
        duration); J and every metric by the one extractor.

        ``scenario``: a shipped name, a file or a :class:`gcs_tools.scenarios.Scenario`. The plant is this
        SITL's own (its settings, noise and airframe): the scenario must start where this plant does, so
        only on a vehicle that has not flown yet. Afterwards the parameters the flight set are put back and
        the vehicle holds the last target in GUIDED (the scenario's mission stays uploaded). For a scenario
        with plant settings, a wind or an airframe of its own use :func:`gcs_tools.scenarios.fly`.
        """
        from .scenarios import Scenario, load_scenario, mission_items
        from .scenarios.airframes import load_plant_airframe
        from .scenarios.flight import scenario_params, truth_trims
        from .scenarios.metrics import extract

        s = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        if seconds is not None:
            s = replace(s, duration_s=float(seconds))
        g = self._gcs()
        hb = g.wait_heartbeat(5.0)
        start = self.truth()
        if hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED or len(start["time_s"]) > 1:
            raise MorphError(
                f"a scenario starts from x_n(0), the plant's initial state: fly {s.name} first, on a "
                "Sitl that has not flown"
            )
        here = tuple(
            float(start[c][0]) for c in ("V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m") if len(start[c])
        )  # the plant writes its log by the hundred rows: it may show none yet
        if here and not np.allclose(here, s.plant.initial.state, rtol=0, atol=1e-9):
            raise MorphError(
                f"this SITL's plant starts at {here}, the scenario {s.name} at "
                f"{s.plant.initial.state}: fly it with gcs_tools.scenarios.fly instead"
            )
        trims = truth_trims(s, load_plant_airframe(s.airframe))
        own = scenario_params(s)
        saved = {name: g.param_get(name).value for name in own}
        for name, value in own.items():
            g.param_set(name, value)
        g.mission_upload(mission_items(s))
        g.set_mode("AUTO")
        g.arm(force=True)
        self._wait_vehicle_time(s.duration_s + 1.5)
        cols = self._truth_until(s.duration_s)
        for name, value in saved.items():
            g.param_set(name, value)
        last = s.targets[-1]  # after the window: hold the last target in GUIDED
        g.set_mode("GUIDED")
        g.command(M.MAV_CMD_DO_CHANGE_SPEED, 0, last.airspeed_m_s)
        g.command(M.MAV_CMD_DO_CHANGE_ALTITUDE, last.alt_m)
        keep = cols["time_s"] <= s.duration_s + 1e-9
        cols = {k: v[keep] for k, v in cols.items()}
        m = extract(cols, s, trims)
        settle = m["settle_time_s"]
        return ScenarioResult(
            controller=self.controller or "default",
            seconds=s.duration_s,
            cost=m["J"],
            settle_time_s=None if math.isnan(settle) else settle,
            final_error={"airspeed_m_s": m["final_airspeed_error_m_s"], "alt_m": m["final_alt_error_m"]},
            truth=cols,
            metrics=m,
        )

    def _wait_vehicle_time(self, t_s: float) -> None:
        """Until ``t_s`` simulated seconds have flown since arming; an error if the clock stops moving."""
        g = self._gcs()
        last, moved = -math.inf, time.monotonic()
        while True:
            msg = g.recv("ATTITUDE", 1.0)
            now = time.monotonic()
            if msg is not None and g.flight_time_s(msg.time_boot_ms) > last:
                last, moved = g.flight_time_s(msg.time_boot_ms), now
                if last >= t_s:
                    return
            if now - moved > STALL_S:
                raise GcsError(f"the vehicle's clock stood still at {max(last, 0.0):.1f} s for {STALL_S:g} s")

    def _truth_until(self, t_s: float) -> dict[str, np.ndarray]:
        deadline = time.monotonic() + STALL_S
        while True:
            cols = self.truth()
            if len(cols["time_s"]) and cols["time_s"][-1] >= t_s - 1e-9:
                return cols
            if time.monotonic() > deadline:
                raise MorphError(f"the truth log stops before {t_s:g} s")
            time.sleep(0.1)

    # --- the processes -------------------------------------------------------------------------
    def stop(self) -> None:
        """Stop every process and keep the whole truth log; safe to call again."""
        if self.stack is not None:
            self.stack.stop()
            self.stack = None
            if self.truth_path.exists():
                self._final_truth = read_truth_rows(self.truth_path)
        if self.client is not None:
            self.client.close()
            self.client = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> Sitl:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __del__(self):
        if getattr(self, "stack", None) is not None:  # never leave children behind, even without ``with``
            self.stop()
