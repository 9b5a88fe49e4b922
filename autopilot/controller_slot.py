"""The vehicle's controller: built through the registry from the parameters, kept current as they change.

The slot builds what CTRL_TYPE selects (or, with CTRL_TYPE -1, the controller named at start), installs it
in the step pipeline, rebuilds it when a controller parameter changes (re-targeted at the active target),
tells it whether the plant runs in lockstep, and hands it each new learned model. A controller that cannot
be built leaves the slot empty with the reason, which the pre-arm check shows.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.airframe import Airframe
from morph_core.errors import MorphError

from .controllers import Controller, Registration, build_controller
from .controllers.builtin import CONTROLLER_PARAM_PREFIXES
from .events import VehicleEvents
from .params import ParamStore
from .pipeline import StepPipeline
from .trim_cache import TrimCache

log = logging.getLogger("autopilot")


class ControllerSlot:
    """``controller`` (or None, ``error`` saying why) of ``pipeline``, flying ``model``."""

    def __init__(
        self,
        params: ParamStore,
        airframe: Airframe,
        model,
        pipeline: StepPipeline,
        events: VehicleEvents,
        external: Registration | None = None,
        xi_now: Callable[[], float | None] = lambda: None,
    ):
        self.params, self.pipeline, self.events, self.external = params, pipeline, events, external
        self.xi_now = xi_now  # where the span is measured now (a design with the span as a state starts there)
        self.trims = TrimCache(airframe)
        self.model = model  # the learned model (LearnedModel) or None
        self.lockstep = True  # what the plant's steps say; controllers budget by it
        self.rebuild()
        params.on_change(self._param_changed)

    @property
    def controller(self) -> Controller | None:
        return self.pipeline.controller

    @property
    def error(self) -> str:
        return self.pipeline.unavailable

    def rebuild(self) -> None:
        try:
            controller, why = (
                build_controller(self.params, self.trims, self.model, self.external, xi_now=self.xi_now()),
                "",
            )
        except MorphError as exc:
            controller, why = None, str(exc)
        if controller is not None:
            controller.set_lockstep(self.lockstep)
        failed = self.pipeline.install(controller, why)
        if failed:
            self.events.say(mavlink.MAV_SEVERITY_WARNING, f"retrim failed: {failed}")

    def set_lockstep(self, lockstep: bool) -> None:
        """The plant runs in lockstep (controllers budget in iterations only) or in real time."""
        if lockstep != self.lockstep:
            self.lockstep = lockstep
            if self.controller is not None:
                self.controller.set_lockstep(lockstep)

    def set_model(self, model) -> bool:
        """A new learned model, between two control steps; the controller re-targets with it.

        A model the active controller cannot use (say, no classifier for csdre_paper) is refused here and
        the controller keeps flying on the one it has."""
        c = self.controller
        if c is not None:
            try:
                c.set_model(model)
            except (MorphError, ValueError) as exc:  # ValueError: numpy's and scipy's own (LinAlgError)
                self.events.say(mavlink.MAV_SEVERITY_WARNING, f"model unusable by {c.name}: {exc}")
                log.warning("model unusable by %s: %s", c.name, exc)
                return False
        self.model = model
        return True

    def _param_changed(self, name: str, _value: float) -> None:
        if name.startswith(CONTROLLER_PARAM_PREFIXES):
            self.rebuild()
