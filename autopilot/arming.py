"""The pre-arm checks: whether the vehicle may arm now, and why not.

As ArduPilot's ``AP_Arming`` (and PX4's arming checks beside the commander), the checks read the other parts
of :class:`~autopilot.vehicle.Vehicle` and change nothing, except that arming in a mode with a target solves
that target's trim (and makes it active): a target with no trim refuses the arm. ARMING_CHECK 0 skips them.
"""

from __future__ import annotations

from .failsafe import Failsafes
from .mission import MissionStore
from .navigator import Navigator
from .params import ParamStore
from .pipeline import StepPipeline
from .status import AUTO, MANUAL, Result, VehicleStatus


class ArmingChecks:
    """The checks over ``status``, ``failsafes`` (the plant heard), the controller of ``pipeline``, ``missions``
    and ``nav`` (each mode's target)."""

    def __init__(
        self,
        params: ParamStore,
        status: VehicleStatus,
        failsafes: Failsafes,
        pipeline: StepPipeline,
        missions: MissionStore,
        nav: Navigator,
    ):
        self.params, self.status, self.failsafes = params, status, failsafes
        self.pipeline, self.missions, self.nav = pipeline, missions, nav

    def failure(self) -> str:
        """The first pre-arm check that fails now ("" if none), without side effects: the trim of the
        mode's target is checked only when arming, since it may need a solve."""
        mode = self.status.mode
        if not self.params.get("ARMING_CHECK") or self.status.armed:
            return ""
        if not self.failsafes.plant_alive():
            return "PreArm: no plant data"
        if self.pipeline.controller is None:
            return f"PreArm: model missing ({self.pipeline.unavailable})"
        if mode == AUTO and len(self.missions.items) < 2:
            return "PreArm: no mission for AUTO"
        if mode != MANUAL and self.nav.mode_target(mode) is None:
            return "PreArm: no target for this mode"
        return ""

    def may_arm(self, force: bool) -> Result:
        """Whether arming may go on (``force``: without the checks); the mode's target made active on success."""
        if not self.params.get("ARMING_CHECK") or force:
            return Result(True)
        failure = self.failure()
        if failure:
            return Result(False, failure)
        target = self.nav.mode_target(self.status.mode) if self.status.mode != MANUAL else None
        if target is not None:  # not None outside MANUAL: failure() said so
            ok = self.nav.set_target(target)
            if not ok.ok:
                return Result(False, f"PreArm: no trim for the target: {ok.reason}")
        return Result(True)
