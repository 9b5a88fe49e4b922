"""The control step as a pipeline of stages, from the estimated state to the actuator command.

    x --reference.shape(x, target, trim, t_s)--> x_c --controller.command(x_c)--> u
      --reference.feed_forward(u, t_s)--> u_r --excitation.shape(u_r, t_s)--> u_x --saturation.apply(u_x)--> command

- the reference stage decides what the controller sees of the state about the active target and what it
  adds to the controller's demand (:class:`autopilot.shaping.ReferenceSelect`: by REF_MODE the TECS-like
  moving reference of :mod:`autopilot.shaping`, the ERR_MAX_SPD / ERR_MAX_ALT clipping of :class:`ErrorClip`,
  or nothing; any :class:`ReferenceShaper` fits);
- the controller is any :class:`~autopilot.controllers.Controller`;
- the excitation stage adds the data campaigns' seeded offsets (:class:`Excitation`, EXC_*);
- saturation clips to the actuators' travel (ELEV_LIMIT, THR_MIN, THR_MAX, span 0..1) and replaces a
  non-finite demand (:class:`Saturation`).

:class:`StepPipeline` holds the stages, the controller and its active target. The autopilot drives it
once per sim-link step; an in-process flight (no sockets) drives the same object the same way::

    pipeline = StepPipeline(controller, Saturation(params.get), reference=ErrorClip(params.get))
    pipeline.set_target(FlightTarget(40.0, 5000.0))
    while flying:
        command = pipeline.step(state.x, state.time_s)
        pipeline.after_command()

Nothing here reads the wall clock: a lockstep flight repeats exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from morph_core.errors import TrimError
from morph_core.longitudinal import STATE_NAMES
from morph_core.simlink import ActuatorCommand, actuator_command
from morph_core.trim import TrimPoint

from .controllers import Controller, FlightTarget
from .controllers.lqr import PAPER_XI

V, H = STATE_NAMES.index("V"), STATE_NAMES.index("h")
#: the span ratio ξ held when neither the command nor a trim gives one: the paper's trim ξ
FALLBACK_XI = PAPER_XI
ParamGetter = Callable[[str], float]


class ReferenceShaper(Protocol):
    """What the controller sees of the state: ``x`` (SI, index-map order) as shaped about the active
    ``target`` and the ``trim`` the controller holds for it (None before it has one), at simulated
    time ``t_s``. A stage may keep state (a rate-limited reference); it never reads the wall clock."""

    def shape(
        self, x: Sequence[float], target: FlightTarget | None, trim: TrimPoint | None, t_s: float
    ) -> Sequence[float]: ...

    def feed_forward(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand:
        """The controller's demand for the state this stage shaped at ``t_s``, plus what the reference adds
        (a moving reference's feed-forward); the identity for a stage that only changes what is seen."""


class CommandShaper(Protocol):
    """A change to the controller's demand at simulated time ``t_s``, before saturation."""

    def shape(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand: ...


class NoShaping:
    """The identity, for either kind of stage: the controller sees the state, its demand goes on as it is."""

    def shape(self, value, *_):
        return value

    def feed_forward(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand:
        return cmd


class ErrorClip:
    """Clip the airspeed and altitude errors the controller sees to ERR_MAX_SPD and ERR_MAX_ALT (0: off).

    A linear law given a 50 m altitude step trades airspeed for height down towards the stall; clipping
    the error makes it climb at a bounded rate instead (the role TECS limits play in ArduPlane)."""

    def __init__(self, param: ParamGetter):
        self.param = param

    def shape(
        self, x: Sequence[float], target: FlightTarget | None, trim: TrimPoint | None, t_s: float
    ) -> Sequence[float]:
        if trim is None:
            return x
        x = list(x)
        for i, ref, name in ((V, trim.airspeed_m_s, "ERR_MAX_SPD"), (H, trim.alt_m, "ERR_MAX_ALT")):
            lim = self.param(name)
            if lim > 0:
                x[i] = ref + max(-lim, min(lim, x[i] - ref))
        return x

    def feed_forward(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand:
        return cmd


class Excitation:
    """The data campaigns' excitation: piecewise-constant Gaussian offsets of elevator (EXC_ELEV, rad) and
    throttle (EXC_THR, %), seeded (EXC_SEED), changing every EXC_PERIOD of simulated time, so a lockstep
    run is reproducible. Off (the identity) while both deviations are 0."""

    def __init__(self, param: ParamGetter):
        self.param = param
        self._slot: int | None = None
        self._offsets: tuple[float, float] | np.ndarray = (0.0, 0.0)

    def shape(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand:
        p = self.param
        e_std, t_std = p("EXC_ELEV"), p("EXC_THR")
        if e_std <= 0 and t_std <= 0:
            return cmd
        slot = int(t_s / p("EXC_PERIOD"))
        if slot != self._slot:
            rng = np.random.default_rng((int(p("EXC_SEED")), slot))
            self._slot, self._offsets = slot, rng.standard_normal(2)
        return ActuatorCommand(
            cmd.elevator_rad + e_std * self._offsets[0], cmd.throttle_pct + t_std * self._offsets[1], cmd.xi
        )


class Saturation:
    """Clip a demand to ELEV_LIMIT (rad), [THR_MIN, THR_MAX] (%) and span [0, 1], read at every step (a
    parameter change applies at once); a non-finite channel becomes 0 rad, THR_MIN or :data:`FALLBACK_XI`."""

    def __init__(self, param: ParamGetter):
        self.param = param

    def apply(self, cmd: ActuatorCommand) -> ActuatorCommand:
        p = self.param
        lim = p("ELEV_LIMIT")
        t_min = p("THR_MIN")
        e, t, s = cmd.elevator_rad, cmd.throttle_pct, cmd.xi
        e = e if math.isfinite(e) else 0.0
        t = t if math.isfinite(t) else t_min
        s = s if math.isfinite(s) else FALLBACK_XI
        # min(hi, max(lo, v)) written out with Python's rule (the first argument wins a tie, so a -0.0
        # stays where it did): the same numbers without the calls
        e = e if e > -lim else -lim
        t = t if t > t_min else t_min
        s = s if s > 0.0 else 0.0
        t_max = p("THR_MAX")
        return actuator_command(e if e < lim else lim, t if t < t_max else t_max, s if s < 1.0 else 1.0)


class StepPipeline:
    """The stages around one controller and its active target (module docstring).

    ``controller`` may be None (none could be built: ``unavailable`` says why); then targets are refused.
    ``last_command`` is the last command that left the pipeline (saturated)."""

    def __init__(
        self,
        controller: Controller | None,
        saturation: Saturation,
        *,
        reference: ReferenceShaper | None = None,
        excitation: CommandShaper | None = None,
    ):
        self.controller = controller
        self.unavailable = ""
        self.saturation = saturation
        self.reference = reference if reference is not None else NoShaping()
        self.excitation = excitation if excitation is not None else NoShaping()
        self.target: FlightTarget | None = None
        self.xi_held: float | None = None
        self.last_command: ActuatorCommand | None = None

    def designed_for(self, target: FlightTarget) -> FlightTarget:
        """The target as the controller is given it: with the span where the vehicle holds it (a span found
        stuck: the design for the input as it is), else as asked (a span pinned by a command included)."""
        if self.xi_held is None:
            return target
        return FlightTarget(target.airspeed_m_s, target.alt_m, self.xi_held)

    def install(self, controller: Controller | None, unavailable: str = "") -> str:
        """Fly ``controller`` from now on, re-targeted at the active target: "" or why that failed."""
        self.controller, self.unavailable = controller, unavailable
        if controller is None or self.target is None:
            return ""
        try:
            controller.set_target(self.designed_for(self.target))
        except TrimError as exc:
            return str(exc)
        return ""

    def set_target(self, target: FlightTarget) -> TrimPoint:
        """Make ``target`` active (the controller re-trims); TrimError, nothing changed, when it cannot."""
        if self.controller is None:
            raise TrimError(f"no controller: {self.unavailable}")
        trim = self.controller.set_target(self.designed_for(target))
        self.target = target
        return trim

    def hold_span(self, xi: float | None) -> str:
        """The designs fly the span held at ξ = ``xi`` (None: free again), re-targeted now: "" or why not (no
        trim there: the controller keeps its design)."""
        old, self.xi_held = self.xi_held, xi
        if self.controller is None or self.target is None:
            return ""
        try:
            self.controller.set_target(self.designed_for(self.target))
        except TrimError as exc:
            self.xi_held = old
            return str(exc)
        return ""

    def step(self, x: Sequence[float], t_s: float) -> ActuatorCommand:
        """The command for estimated state ``x`` at simulated time ``t_s``."""
        c = self.controller
        if c is None or self.target is None:  # armed by force with nothing to fly: hold
            return self.hold()
        ref = self.reference
        demand = ref.feed_forward(c.command(ref.shape(x, self.target, c.trim, t_s)), t_s)
        return self.saturate(self.excitation.shape(demand, t_s))

    def after_command(self) -> None:
        """The command is out: the controller may prepare the next step (a pipelined solve)."""
        if self.controller is not None:
            self.controller.refresh()

    def saturate(self, cmd: ActuatorCommand) -> ActuatorCommand:
        self.last_command = self.saturation.apply(cmd)
        return self.last_command

    def hold(self) -> ActuatorCommand:
        """What to hold without a usable state (a silent plant, a non-finite state): the active trim."""
        trim = self.controller.trim if self.controller is not None else None
        if trim is not None:
            return self.saturate(ActuatorCommand(trim.elevator_rad, trim.throttle_pct, trim.xi))
        if self.last_command is not None:
            return self.last_command
        return self.saturate(ActuatorCommand(0.0, self.saturation.param("THR_MIN"), FALLBACK_XI))
