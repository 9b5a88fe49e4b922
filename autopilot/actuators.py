"""Do the actuators follow their commands? The vehicle's actuator monitor, and what it tells the designs.

Every step the plant reports where the actuators are (the sim link's measured positions) and the vehicle knows
what it commanded. The monitor runs a model of each actuator as the designs take it (the span: the rate limit
SPAN_RATE_MAX and the lag SPAN_LAG; elevator and throttle: instant) driven by the commands, and compares what the
model says with what is measured:

- **displacement test**: over the last ``WINDOW_S`` the model moved by dm and the (low-passed) measurement by dy.
  Only windows where the model moved clearly (|dm| >= max(``MOVE_MIN``, 6 sigma), sigma the measurement's noise
  after the filter, estimated online) are judged: a measurement that did not move (|dy| below a quarter of
  ``MOVE_MIN`` and 4 sigma) is a stuck actuator, one that moved with dy/dm below ``SLOW_RATIO`` a slow one (its
  rate estimated as |dy| / ``WINDOW_S``). A healthy rate-limited span moves as the
  model does (dy/dm = 1), so the test never fires on it; white noise of up to 30 % of travel leaves no window
  judged (a 0.25 /s span cannot move 6 sigma in a window), so noise does not make a jam either;
- **gap test**: the measurement stays more than ``GAP_MIN`` (or 5 sigma) away from the model for ``CONFIRM_S``:
  the actuator does not follow (stuck if it does not move, else slow).

Evidence must hold for ``CONFIRM_S`` (stuck) or ``SLOW_CONFIRM_S`` (slow) before the monitor says so. Then, once:

- a stuck span: STATUSTEXT "Span stuck at X ...", ACT_STATE bit 2, ACT_SPAN_HELD = X; the vehicle's designs are
  re-made for the span held at X (the step pipeline re-targets the controller with ``span = X``). Every
  ``PROBE_EVERY_S`` the span is commanded ``PROBE_STEP`` towards mid-travel for ``PROBE_S``: if it moves at least
  half as the model says, it follows again ("Span follows again", the bit and the hold cleared);
- a slow span: STATUSTEXT "Span slow ...", ACT_STATE bit 4, ACT_SPAN_RATE = the measured rate: the designs take it
  as the span's rate limit (``ActuatorLimits``), so the controller is rebuilt for it, starting where the span is;
- elevator or throttle not following: STATUSTEXT and ACT_STATE bit 8 / 16 (the plant this vehicle flies cannot
  jam them; no design holds a target with a stuck elevator, so nothing is re-made for it).

A span pinned by a command (DO_SET_SERVO, DO_SET_ACTUATOR) is said the same way (bit 1, ACT_SPAN_HELD) and the
designs fly it as it is (its target carries the span). Writing ACT_STATE = 0 clears what was found and tests
afresh (a slow span then flies at SPAN_RATE_MAX again until it shows otherwise).

Only simulated time enters (``t_s``): a lockstep flight repeats exactly.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core import kernels
from morph_core.simlink import ActuatorCommand

STATE_PINNED, STATE_STUCK, STATE_SLOW, STATE_ELEVATOR, STATE_THROTTLE = 1, 2, 4, 8, 16
WINDOW_S = 0.5
FILTER_S = 0.1  # low-pass of the measured positions
NOISE_S = 2.0  # time constant of the noise estimate
MOVE_MIN = {"elevator": 0.05, "throttle": 5.0, "span": 0.04}  # rad, %, span ratio: a clear move in a window
GAP_MIN = {"elevator": 0.1, "throttle": 10.0, "span": 0.08}
SLOW_RATIO = 0.6
CONFIRM_S = 0.3
SLOW_CONFIRM_S = 1.0
PROBE_EVERY_S = 10.0
PROBE_S = 1.0
PROBE_STEP = 0.05
_SPAN_MID = 0.5
_ATTR = {"elevator": "elevator_rad", "throttle": "throttle_pct", "span": "xi"}


@dataclass(frozen=True)
class Finding:
    """What the monitor found on one channel: ``kind`` "stuck" or "slow", the ``position`` it sits at (stuck) or
    its ``rate_per_s`` (slow; span ratio, rad or % per second)."""

    channel: str
    kind: str
    position: float
    rate_per_s: float


class _Channel:
    """The model of one actuator and the two tests (module docstring)."""

    def __init__(self, name: str, rate_per_s: float, lag_s: float):
        self.name, self.rate, self.lag = name, rate_per_s, lag_s
        self.reset()

    def reset(self) -> None:
        self.model: float | None = None
        self.filtered: float | None = None
        self.var = 0.0
        self.history: deque[tuple[float, float, float]] = deque()
        self.stuck_since: float | None = None
        self.slow_since: float | None = None
        self.gap_since: float | None = None

    def sigma(self) -> float:
        """The filtered measurement's noise (its raw noise through the low-pass)."""
        return math.sqrt(self.var) * math.sqrt(0.5 * 0.01 / FILTER_S)

    def step(self, t_s: float, dt: float, command: float, measured: float) -> Finding | None:
        if self.model is None:
            self.model = self.filtered = measured
            self.history.append((t_s, measured, measured))
            return None
        # the model: the lag, then the rate limit, as the plant moves an actuator
        target = command if self.lag <= 0 else self.model + (command - self.model) * (1 - math.exp(-dt / self.lag))
        move = target - self.model
        if math.isfinite(self.rate):
            move = max(-self.rate * dt, min(self.rate * dt, move))
        self.model += move
        a = dt / (FILTER_S + dt)
        assert self.filtered is not None  # set with the model on the first sample
        resid = measured - self.filtered
        self.filtered += a * resid
        self.var += dt / (NOISE_S + dt) * (resid * resid - self.var)
        self.history.append((t_s, self.model, self.filtered))
        while self.history and self.history[0][0] < t_s - WINDOW_S - 1e-9:
            self.history.popleft()
        return self._judge(t_s)

    def _judge(self, t_s: float) -> Finding | None:
        t0, m0, y0 = self.history[0]
        _, m1, y1 = self.history[-1]
        if t_s - t0 < WINDOW_S - 1e-9:
            return None
        sigma = self.sigma()
        dm, dy = m1 - m0, y1 - y0
        judged = abs(dm) >= max(MOVE_MIN[self.name], 6.0 * sigma * math.sqrt(2.0))
        ratio = dy / dm if judged else 1.0
        gap = abs(y1 - m1) > max(GAP_MIN[self.name], 5.0 * sigma)
        self.gap_since = (self.gap_since if self.gap_since is not None else t_s) if gap else None
        still = abs(dy) < max(0.25 * MOVE_MIN[self.name], 4.0 * sigma * math.sqrt(2.0))
        stuck = still and (judged or self.gap_since is not None)
        slow = not still and ((judged and ratio < SLOW_RATIO) or self.gap_since is not None)
        self.stuck_since = (self.stuck_since if self.stuck_since is not None else t_s) if stuck else None
        self.slow_since = (self.slow_since if self.slow_since is not None else t_s) if slow else None
        if self.stuck_since is not None and t_s - self.stuck_since >= CONFIRM_S:
            return Finding(self.name, "stuck", y1, 0.0)
        if self.slow_since is not None and t_s - self.slow_since >= SLOW_CONFIRM_S:
            return Finding(self.name, "slow", y1, abs(dy) / WINDOW_S)
        return None


_NAMES = ("elevator", "throttle", "span")


class _PythonChannels:
    """The three channels as :class:`_Channel` objects (``MORPH_COMPILED=0``)."""

    def __init__(self, span_rate: float, span_lag: float):
        self.by_name = {
            "elevator": _Channel("elevator", math.inf, 0.0),
            "throttle": _Channel("throttle", math.inf, 0.0),
            "span": _Channel("span", span_rate, span_lag),
        }
        self._span = self.by_name["span"]

    def reset(self, name: str | None = None) -> None:
        """Channel ``name`` (None: every one) starts again."""
        for ch in self.by_name.values() if name is None else (self.by_name[name],):
            ch.reset()

    def step(self, t_s: float, dt: float, command: ActuatorCommand, measured: ActuatorCommand) -> list[Finding]:
        """The findings of this step, channel by channel (a non-finite pair is skipped: judged again from
        the next one)."""
        found = []
        for ch, cmd, pos in zip(
            self.by_name.values(),
            (command.elevator_rad, command.throttle_pct, command.xi),
            (measured.elevator_rad, measured.throttle_pct, measured.xi),
        ):
            if math.isfinite(cmd) and math.isfinite(pos):
                finding = ch.step(t_s, dt, cmd, pos)
                if finding is not None:
                    found.append(finding)
        return found

    @property
    def models(self) -> tuple[float | None, float | None, float | None]:
        """Where each channel's model puts the actuator now (elevator, throttle, span; None before its first
        reading)."""
        e, t, s = (ch.model for ch in self.by_name.values())
        return e, t, s

    @property
    def span_filtered(self) -> float | None:
        return self._span.filtered

    @property
    def span_rate(self) -> float:
        return self._span.rate

    def set_span_model(self, rate: float, lag: float | None = None) -> None:
        self._span.rate = rate
        if lag is not None:
            self._span.lag = lag


class _CompiledChannels:
    """The three channels on :mod:`morph_core.kernels.actuators`: one call per step, the same numbers."""

    def __init__(self, span_rate: float, span_lag: float):
        from morph_core.kernels import actuators as k

        self.k = k
        self.state = k.new_state(
            (math.inf, math.inf, span_rate),
            (0.0, 0.0, span_lag),
            tuple(MOVE_MIN[n] for n in _NAMES),
            tuple(GAP_MIN[n] for n in _NAMES),
        )
        self._dt_floor = 0.01
        self.ring = k.new_ring(k.ring_capacity(WINDOW_S, self._dt_floor))
        self.consts = np.array((WINDOW_S, FILTER_S, NOISE_S, SLOW_RATIO, CONFIRM_S, SLOW_CONFIRM_S))
        self._span = 2 * k.N_CHANNEL
        self._models = slice(k.C_MODEL, 3 * k.N_CHANNEL, k.N_CHANNEL)  # each channel's model slot
        # loaded on a thread now, not in the first control step (kernels.Preload says why)
        self._loading: kernels.Preload | None = kernels.Preload(
            (k.observe, (self.state, self.ring, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self.consts))
        )

    def reset(self, name: str | None = None) -> None:
        for i in range(3) if name is None else (_NAMES.index(name),):
            self.k.reset_channel(self.state, i)

    def step(self, t_s: float, dt: float, command: ActuatorCommand, measured: ActuatorCommand) -> list[Finding]:
        if self._loading is not None:
            self._loading.wait()
            self._loading = None
        if 0.0 < dt < self._dt_floor:  # a window of shorter steps holds more entries
            self._dt_floor = dt
            capacity = self.k.ring_capacity(WINDOW_S, dt)
            if capacity > self.ring.shape[1]:
                self.ring = self.k.grown_ring(self.state, self.ring, capacity)
        n = self.k.observe(
            self.state,
            self.ring,
            t_s,
            dt,
            command.elevator_rad,
            command.throttle_pct,
            command.xi,
            measured.elevator_rad,
            measured.throttle_pct,
            measured.xi,
            self.consts,
        )
        if not n:
            return []
        k, found = self.k, []
        for i, name in enumerate(_NAMES):
            o = k.B_OUT + i * k.N_OUT
            kind = self.state[o + k.O_KIND]
            if kind != k.KIND_NONE:
                found.append(
                    Finding(
                        name,
                        "stuck" if kind == k.KIND_STUCK else "slow",
                        float(self.state[o + k.O_POSITION]),
                        float(self.state[o + k.O_RATE]),
                    )
                )
        return found

    @property
    def models(self) -> tuple[float | None, float | None, float | None]:
        """Where each channel's model puts the actuator now (elevator, throttle, span; None before its first
        reading)."""
        e, t, s = self.state[self._models].tolist()  # one view of the three channels' model slots
        return (None if e != e else e, None if t != t else t, None if s != s else s)  # NaN: none yet

    @property
    def span_filtered(self) -> float | None:
        v = float(self.state[self._span + self.k.C_FILTERED])
        return None if math.isnan(v) else v

    @property
    def span_rate(self) -> float:
        return float(self.state[self._span + self.k.C_RATE])

    def set_span_model(self, rate: float, lag: float | None = None) -> None:
        self.state[self._span + self.k.C_RATE] = rate
        if lag is not None:
            self.state[self._span + self.k.C_LAG] = lag


def _channels(span_rate: float, span_lag: float) -> _PythonChannels | _CompiledChannels:
    """The compiled bank, or the Python one (``MORPH_COMPILED=0``, no numba)."""
    return (_CompiledChannels if kernels.enabled() else _PythonChannels)(span_rate, span_lag)


class ActuatorMonitor:
    """The vehicle's monitor (module docstring). ``params`` is the vehicle's ParamStore (read: SPAN_RATE_MAX,
    SPAN_LAG; written: ACT_STATE, ACT_SPAN_HELD, ACT_SPAN_RATE), ``say(severity, text)`` queues a STATUSTEXT,
    ``hold(xi or None)`` makes the designs fly the span held there (or free again)."""

    def __init__(self, params, say: Callable[[int, str], None], hold: Callable[[float | None], None]):
        self.params, self.say, self.hold = params, say, hold
        self._writing = False
        self.pinned: float | None = None
        self.findings: list[Finding] = []
        self.probe: float | None = None  # the span command of a probe running now
        self._reset_state()
        for name, value in (("ACT_STATE", 0.0), ("ACT_SPAN_HELD", -1.0), ("ACT_SPAN_RATE", 0.0)):
            self._set(name, value)  # a stale finding is never read back at boot
        params.on_change(self._param_changed)

    def _reset_state(self) -> None:
        p = self.params
        measured_rate = p.get("ACT_SPAN_RATE")
        rate = min(p.get("SPAN_RATE_MAX"), measured_rate) if measured_rate > 0 else p.get("SPAN_RATE_MAX")
        self.channels = _channels(rate, p.get("SPAN_LAG"))
        self.stuck: float | None = None
        self.state = STATE_PINNED if self.pinned is not None else 0
        self._t: float | None = None
        self._next_probe: float | None = None
        self._probe_end: float | None = None
        self._probe_from = 0.0
        self.probe = None

    # --- parameters ------------------------------------------------------------------
    def _set(self, name: str, value: float) -> None:
        self._writing = True
        try:
            self.params.set(name, value)
        finally:
            self._writing = False

    def _param_changed(self, name: str, value: float) -> None:
        if self._writing:
            return
        if name == "ACT_STATE" and value == 0:  # the user: forget what was found and test afresh
            was_stuck = self.stuck is not None
            self._set("ACT_SPAN_RATE", 0.0)
            self._reset_state()
            self._set("ACT_STATE", float(self.state))
            self._set("ACT_SPAN_HELD", -1.0 if self.pinned is None else self.pinned)
            if was_stuck:
                self.hold(None)
            self.say(mavlink.MAV_SEVERITY_INFO, "Actuators: findings cleared, testing afresh")
        elif name in ("SPAN_RATE_MAX", "SPAN_LAG"):
            measured = self.params.get("ACT_SPAN_RATE")
            self.channels.set_span_model(
                min(self.params.get("SPAN_RATE_MAX"), measured) if measured > 0 else self.params.get("SPAN_RATE_MAX"),
                self.params.get("SPAN_LAG"),
            )

    def _publish(self) -> None:
        self._set("ACT_STATE", float(self.state))
        held = self.stuck if self.stuck is not None else self.pinned
        self._set("ACT_SPAN_HELD", -1.0 if held is None else round(held, 4))

    # --- the pin ----------------------------------------------------------------------
    def span_pinned(self, xi: float | None) -> None:
        """A command pinned the span at ξ = ``xi`` (None: released): said once, shown in ACT_STATE."""
        if xi == self.pinned:
            return
        self.pinned = xi
        if xi is None:
            self.state &= ~STATE_PINNED
            self.say(mavlink.MAV_SEVERITY_INFO, "Span released: the designs move it again")
        else:
            self.state |= STATE_PINNED
            self.say(mavlink.MAV_SEVERITY_NOTICE, f"Span pinned at {xi:.2f}: elevator and throttle re-designed for it")
        self._publish()

    # --- every step -------------------------------------------------------------------
    def observe(self, t_s: float, command: ActuatorCommand | None, measured: ActuatorCommand) -> None:
        """One step: what was commanded for it (``command``, saturated; None before the first) and where the
        actuators were during it (``measured``)."""
        if command is None or not math.isfinite(t_s):
            return
        if self._t is not None and not 0.0 < t_s - self._t <= 1.0:  # a restart or a gap: start the models again
            self.channels.reset()
        dt = 0.0 if self._t is None else t_s - self._t
        self._t = t_s
        # a hostile or missing reading (not finite) is skipped: judged again from the next one
        for finding in self.channels.step(t_s, dt, command, measured):
            self._found(finding, getattr(command, _ATTR[finding.channel]), t_s)
        if self.stuck is not None:  # the probe runs only while the span is taken as stuck
            self._probe(t_s, measured.xi)

    def _found(self, f: Finding, command: float, t_s: float) -> None:
        if f.channel != "span":
            bit = STATE_ELEVATOR if f.channel == "elevator" else STATE_THROTTLE
            if not self.state & bit:
                self.state |= bit
                self.findings.append(f)
                unit = "rad" if f.channel == "elevator" else "%"
                self.say(
                    mavlink.MAV_SEVERITY_CRITICAL,
                    f"{f.channel.capitalize()} not following its command ({f.kind} at {f.position:.3g} {unit})",
                )
                self._publish()
            return
        if f.kind == "stuck" and self.stuck is None:
            self.stuck = f.position
            self.state = (self.state | STATE_STUCK) & ~STATE_SLOW
            self.findings.append(f)
            self.say(
                mavlink.MAV_SEVERITY_CRITICAL,
                f"Span stuck at {f.position:.2f} (commanded {command:.2f}): elevator and throttle re-designed for it",
            )
            self._publish()
            self.hold(f.position)
            self.channels.reset("span")
            self._next_probe = t_s + PROBE_EVERY_S
        elif f.kind == "slow" and self.stuck is None:
            rate = max(1e-3, f.rate_per_s)
            span_rate = self.channels.span_rate
            if rate < 0.8 * span_rate:
                self.state |= STATE_SLOW
                self.findings.append(f)
                self.say(
                    mavlink.MAV_SEVERITY_WARNING,
                    f"Span slow: {rate:.3f} /s against {span_rate:.3f} /s: the designs take {rate:.3f} /s",
                )
                self.channels.set_span_model(rate)
                self.channels.reset("span")
                self._set("ACT_SPAN_RATE", round(rate, 4))  # the slot rebuilds the controller for it
                self._publish()

    def _probe(self, t_s: float, xi_measured: float) -> None:
        """While the span is taken as stuck: every PROBE_EVERY_S a small step, and its answer."""
        if self.stuck is None or self._next_probe is None:
            return
        if self.probe is None and t_s >= self._next_probe:
            self.probe = self.stuck + (PROBE_STEP if self.stuck <= _SPAN_MID else -PROBE_STEP)
            self._probe_end = t_s + PROBE_S
            filtered = self.channels.span_filtered
            self._probe_from = filtered if filtered is not None else self.stuck
            return
        if self.probe is not None and self._probe_end is not None and t_s >= self._probe_end:
            moved = (self.channels.span_filtered or self.stuck) - self._probe_from
            asked = self.probe - self.stuck
            self.probe = None
            if math.isfinite(moved) and moved / asked >= 0.5:
                self.stuck = None
                self.state &= ~STATE_STUCK
                self.say(mavlink.MAV_SEVERITY_INFO, "Span follows again: the designs move it again")
                self._publish()
                self.hold(None)
                self.channels.reset("span")
                self._next_probe = None
            else:
                self._next_probe = t_s + PROBE_EVERY_S
