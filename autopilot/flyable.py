"""Can the active controller fly a candidate model? Asked before the model is accepted, never on the control thread.

The candidate controller is made by the vehicle's own build path (the controller registry,
:func:`autopilot.controllers.build_controller`, with the CTRL_TYPE and weights the vehicle has now) with a
trim cache of its own, so nothing the control thread uses is touched. It must re-target at the vehicle's
current target (or, with none yet, the target the current state gives, else the paper's trim) and solve
its own problem there (``solve_check``: for the coordinated controllers the Nash game) in lockstep budget
(iterations only: the verdict never depends on the machine's load), and the trim there must lie within
reach of the model's data (its coverage, :mod:`.learning.coverage`: a model never flown near a target is
not trusted there). A controller that does not use the learned model (``uses_model`` False: the LQR ones)
flies any model: passed.
"""

from __future__ import annotations

import math

import numpy as np

from morph_core.airframe import Airframe
from morph_core.errors import MorphError

from .controllers import FlightTarget, Registration, build_controller
from .learning.acceptance import Check
from .params import ParamStore
from .trim_cache import TrimCache
from .vehicle import Vehicle

DEFAULT_TARGET = FlightTarget(40.0, 5000.0)  # the paper's trim: when the vehicle has no target nor state
#: what the check changes of the vehicle's parameters: the ADP's pre-convergence is learning, not solving (and
#: seconds of CPU); whether its model is usable at the trim (linearization, Riccati) is checked without it
_CHECK_OVERRIDES = {"ADP_PRE": 0.0}


class _CheckParams:
    """The vehicle's parameters as the build path reads them (``get``), with ``_CHECK_OVERRIDES``."""

    def __init__(self, params: ParamStore):
        self._params = params

    def get(self, name: str) -> float:
        return _CHECK_OVERRIDES[name] if name in _CHECK_OVERRIDES else self._params.get(name)


class ControllerCheck:
    """``check(model) -> Check``: whether the controller the parameters choose solves with ``model`` at the
    vehicle's target. Before the vehicle exists (the start's checks) ``vehicle`` is None: the paper's trim.
    ``external``: the controller named at start (CTRL_TYPE -1)."""

    def __init__(
        self,
        params: ParamStore,
        airframe: Airframe,
        vehicle: Vehicle | None = None,
        external: Registration | None = None,
    ):
        self.params, self.airframe, self.vehicle, self.external = params, airframe, vehicle, external

    def target(self) -> FlightTarget:
        v = self.vehicle
        if v is None:
            return DEFAULT_TARGET
        if v.target is not None:
            return v.target
        s = v.state
        if s is None or not (math.isfinite(s.airspeed_m_s) and math.isfinite(s.alt_m)):
            return DEFAULT_TARGET
        p = self.params
        return FlightTarget(
            min(max(s.airspeed_m_s, p.get("AIRSPEED_MIN")), p.get("AIRSPEED_MAX")),
            min(max(s.alt_m, p.get("ALT_MIN")), p.get("ALT_MAX")),
        )

    def __call__(self, model) -> Check:
        target = self.target()
        where = f"V = {target.airspeed_m_s:g} m/s, h = {target.alt_m:g} m"
        try:
            ctrl = build_controller(_CheckParams(self.params), TrimCache(self.airframe), model, self.external)
        except MorphError as exc:
            return Check(f"the controller cannot be built with it: {exc}")
        if not ctrl.uses_model:
            return Check(metrics={"controller": ctrl.name, "uses_model": False})
        ctrl.set_lockstep(True)
        try:
            with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
                trim = ctrl.set_target(target)
                x = trim.state  # a tuple, as the estimator's state in flight
                why = ctrl.solve_check(x)
                cmd = ctrl.command(x)
        except (MorphError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            return Check(f"{ctrl.name} cannot fly it at {where}: {exc}")
        metrics = {"controller": ctrl.name, "uses_model": True, "target": [target.airspeed_m_s, target.alt_m]}
        coverage = getattr(model, "coverage", None)
        outside = coverage.outside(target.airspeed_m_s, target.alt_m, trim.alpha_rad, trim.xi) if coverage else ""
        if outside:  # the trim may be the file's (TRIM_SRC 0): the model's own data decide
            return Check(f"{ctrl.name} cannot fly it at {where}: the trim there, {outside}", metrics)
        if why:
            return Check(f"{ctrl.name} cannot solve its own problem at {where}: {why}", metrics)
        if not all(map(math.isfinite, (cmd.elevator_rad, cmd.throttle_pct, cmd.span_ratio))):
            return Check(f"{ctrl.name} commands non-finite outputs at {where} with it", metrics)
        return Check(metrics=metrics)
