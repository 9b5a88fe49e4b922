"""The truth plant: actuators, RK4 integration of the paper's model, sensors. No I/O.

One :meth:`Plant.step` advances one physics step of ``settings.step_s`` with the
actuator demand held over the step (zero-order hold, as a real servo loop).

Without a wind the plant integrates the paper's eq. (1) as it stands. With a wind
(:mod:`sitl_plant.wind`) it integrates the inertial motion with the air-relative
forces (:func:`morph_core.longitudinal.derivatives_in_wind`), the wind held over
each step; ``state`` stays the air-relative [V_a, alpha_a, theta, q, h] that the
pitot, the vane, the controllers and the cost are about.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import methodcaller

import numpy as np

from morph_core import kernels
from morph_core.airframe import Airframe
from morph_core.errors import MorphError
from morph_core.longitudinal import atmosphere, derivatives, derivatives_in_wind, relative_state, specific_force_body
from morph_core.simlink import (
    ActuatorCommand,
    SimState,
    actuator_command,
    encode_state,
    fast_codec,
    indicated_airspeed_m_s,
    latlon_on_track,
    state_velocity_ned,
)

from .settings import PlantSettings
from .wind import WindModel, WindSample, WindSettings


class PlantDiverged(MorphError):
    """The simulated aircraft left the model's domain (crashed, stalled to V <= 0, NaN)."""


def diverged(time_us: int, y) -> PlantDiverged:
    """The error for a step that ended at ``y`` = [V, alpha, theta, q, h, ...] outside the domain."""
    what = "hit the ground" if y[4] < 0.0 else "left the flight envelope"
    return PlantDiverged(
        f"aircraft {what} at t = {time_us / 1e6:.2f} s (V, alpha, theta, q, h = {', '.join(f'{v:.4g}' for v in y[:5])})"
    )


@dataclass
class FaultCounters:
    """Bad input the plant has seen and survived; each kind is logged once."""

    bad_bytes: int = 0  # unparsable frames, bad CRC, garbage
    unknown_messages: int = 0  # valid MAVLink the plant does not handle
    nonfinite_commands: int = 0  # commands with a NaN/inf channel (that channel held)
    out_of_range_commands: int = 0  # commands clamped into the actuator limits
    no_lockstep_flag: int = 0  # lockstep commands lacking flags bit 0 (stepped anyway)

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


def rk4_step(f, y, h):
    """One classical Runge-Kutta step of y' = f(y) for a tuple y."""
    k1 = f(y)
    k2 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k1)))
    k3 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k2)))
    k4 = f(tuple(a + h * b for a, b in zip(y, k3)))
    return tuple(a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))


def _accepted(value: float, previous: float, lo: float, hi: float) -> tuple[float, bool, bool]:
    """A commanded channel as the plant takes it, whether it was not finite (``previous`` held), and
    whether it was out of [lo, hi] (clamped)."""
    if not math.isfinite(value):
        return previous, True, False
    if value < lo or value > hi:
        return min(hi, max(lo, value)), False, True
    return value, False, False


def _lag(position: float, demand: float, tau_s: float, dt_s: float) -> float:
    if tau_s <= 0.0:
        return demand
    return position + (demand - position) * (1.0 - math.exp(-dt_s / tau_s))


class _Held:
    """An attribute of the plant that its compiled step holds (:class:`~sitl_plant.compiled_step.CompiledStep`:
    built from the kernel's buffer when first read after a step, written into it when set); without the
    compiled step, a plain attribute."""

    def __init__(self, getter: str, setter: str):
        self.get, self.set = methodcaller(getter), setter

    def __set_name__(self, owner, name: str) -> None:
        self.plain = "_plain" + name

    def __get__(self, plant, owner=None):
        if plant is None:
            return self
        c = plant._compiled
        return plant.__dict__[self.plain] if c is None else self.get(c)

    def __set__(self, plant, value) -> None:
        c = plant._compiled
        if c is None:
            plant.__dict__[self.plain] = value
        else:
            getattr(c, self.set)(value)


@dataclass
class Plant:
    """Truth simulation of the aircraft. ``state`` is [V, alpha, theta, q, h] (SI), air-relative.

    ``wind``: None keeps the paper's still air (and its code path, bit for bit); a
    :class:`WindSettings` (even a calm one) flies the inertial motion through that wind, with
    the turbulence drawn from its own stream derived from ``settings.seed``. The initial state
    of the settings is then air-relative too: the aircraft starts at that airspeed and angle of
    attack in the wind at t = 0.
    """

    airframe: Airframe
    settings: PlantSettings
    wind: WindSettings | None = None
    faults: FaultCounters = field(default_factory=FaultCounters)

    def __post_init__(self) -> None:
        self._compiled = None  # set last: until then the attributes below are plain ones
        s = self.settings
        self.rng = np.random.default_rng(s.seed)
        self.state = s.initial.state
        self.track_m = 0.0
        self.steps = 0
        self._step_us = s.step_us  # settings are frozen: read once, not per step
        self.wind_model = None if self.wind is None else WindModel(self.wind, s.seed, s.step_s)
        self.wind_sample = None
        self._inertial = self.state  # [V_k, alpha_k, theta, q, h], kept in a wind only
        if self.wind_model is not None:
            _, _, theta, _, h = self.state
            self.wind_sample = w = self.wind_model.sample(0, h, theta)
            self._inertial = relative_state(self.state, -w.x_m_s, -w.z_m_s)
        xi0 = s.xi_fixed if s.xi_fixed is not None else s.initial.span
        # Elevator and throttle start where the first command puts them.
        self.actuators = ActuatorCommand(math.nan, math.nan, xi0)
        self.applied = self.actuators
        self.demand = ActuatorCommand(0.0, 0.0, xi0)
        self._noisy = any(v > 0 for v in vars(s.noise).values())
        self._sensor_noise = (0.0,) * 5
        # the same step on the compiled kernels (MORPH_COMPILED=0: the code below), in still air and
        # in a wind (there with the wind model's own compiled state: one call per step)
        if kernels.enabled():
            from .compiled_step import CompiledStep

            self._compiled = CompiledStep(self)

    @property
    def time_us(self) -> int:
        return self.steps * self._step_us

    # --- what the compiled step holds (_Held: built when read, written through when set) ---------------
    state = _Held("get_state", "set_state")
    _inertial = _Held("get_inertial", "set_inertial")
    track_m = _Held("get_track", "set_track")
    actuators = _Held("get_actuators", "set_actuators")
    applied = _Held("get_applied", "set_applied")  # set: until the next step
    _sensor_noise = _Held("get_noise", "set_noise")  # set: until the next step
    wind_sample = _Held("get_wind_sample", "set_wind_sample")  # the wind now, held over the next step

    # --- commands -------------------------------------------------------
    def set_demand(self, cmd: ActuatorCommand) -> ActuatorCommand:
        """Accept a command: non-finite channels hold their last value, the rest are clamped."""
        a = self.settings.actuators
        e, t, s = cmd.elevator_rad, cmd.throttle_pct, cmd.xi
        lim, t_min, t_max = a.elevator_limit_rad, a.throttle_min_pct, a.throttle_max_pct
        # channel by channel, written out (once per step): a finite value in its range passes as it is
        if not (-lim <= e <= lim and t_min <= t <= t_max and 0.0 <= s <= 1.0):
            last = self.demand
            e, bad_e, out_e = _accepted(e, last.elevator_rad, -lim, lim)
            t, bad_t, out_t = _accepted(t, last.throttle_pct, t_min, t_max)
            s, bad_s, out_s = _accepted(s, last.xi, 0.0, 1.0)
            self.faults.nonfinite_commands += bad_e or bad_t or bad_s
            self.faults.out_of_range_commands += out_e or out_t or out_s
        self.demand = actuator_command(e, t, s)  # ActuatorCommand(e, t, s), made faster
        return self.demand

    # --- physics --------------------------------------------------------
    def _move_actuators(self, dt: float) -> None:
        s, a, d = self.settings, self.settings.actuators, self.demand
        pos = self.actuators
        elevator = (
            d.elevator_rad
            if math.isnan(pos.elevator_rad)
            else _lag(pos.elevator_rad, d.elevator_rad, a.elevator_lag_s, dt)
        )
        throttle = (
            d.throttle_pct
            if math.isnan(pos.throttle_pct)
            else _lag(pos.throttle_pct, d.throttle_pct, a.throttle_lag_s, dt)
        )
        if s.xi_fixed is not None:
            xi = s.xi_fixed
        else:
            target = _lag(pos.xi, d.xi, a.span_lag_s, dt)
            max_move = a.span_rate_limit_per_s * dt
            xi = pos.xi + min(max_move, max(-max_move, target - pos.xi))
        self.actuators = ActuatorCommand(elevator, throttle, xi)
        if self._noisy:
            draws = self.rng.standard_normal(8)
            n = s.noise
            e_std, t_std, x_std = n.actuator_std
            self.applied = ActuatorCommand(
                min(a.elevator_limit_rad, max(-a.elevator_limit_rad, elevator + e_std * draws[0])),
                min(a.throttle_max_pct, max(a.throttle_min_pct, throttle + t_std * draws[1])),
                min(1.0, max(0.0, xi + x_std * draws[2])),
            )
            self._sensor_noise = tuple(sd * w for sd, w in zip(n.sensor_std, draws[3:]))
        else:
            self.applied = self.actuators

    def step(self) -> None:
        """Advance one physics step with the current demand."""
        if self._compiled is not None:
            self._compiled.step(self)
            return
        dt = self.settings.step_s
        self._move_actuators(dt)
        if self.wind_model is not None:
            self._step_in_wind(dt)
            return
        af, u = self.airframe, self.applied
        de, dt_pct, xi = u.elevator_rad, u.throttle_pct, u.xi

        def f(y):
            d = derivatives(af, y[:5], de, dt_pct, xi)
            return (*d, y[0] * math.cos(y[2] - y[1]))  # along-track ground distance

        y = rk4_step(f, (*self.state, self.track_m), dt)
        self._check(y)
        self.state, self.track_m = y[:5], y[5]
        self.steps += 1

    def _step_in_wind(self, dt: float) -> None:
        """The step in a wind: the inertial state through the air-relative forces, the wind held
        over the step (zero-order hold), then the wind moved on with the airspeed flown."""
        af, u, w = self.airframe, self.applied, self.wind_sample
        assert w is not None and self.wind_model is not None  # step() comes here only with a wind
        de, dt_pct, xi, wx, wz = u.elevator_rad, u.throttle_pct, u.xi, w.x_m_s, w.z_m_s

        def f(y):
            d = derivatives_in_wind(af, y[:5], de, dt_pct, xi, wx, wz)
            return (*d, y[0] * math.cos(y[2] - y[1]))  # along-track ground distance

        y = rk4_step(f, (*self._inertial, self.track_m), dt)
        self._check(y)
        airspeed, alt = self.state[0], self.state[4]
        self.wind_model.advance(airspeed, alt, dt)
        sample = self.wind_model.sample((self.steps + 1) * self.settings.step_us, y[4], y[2])
        air = relative_state(y[:5], sample.x_m_s, sample.z_m_s)
        self._check((*air, y[5]))
        self._inertial, self.state, self.track_m, self.wind_sample = y[:5], air, y[5], sample
        self.steps += 1

    def _check(self, y) -> None:
        if not all(map(math.isfinite, y)) or y[0] <= 0.0 or y[4] < 0.0:
            raise diverged(self.time_us, y)

    @property
    def inertial_state(self) -> tuple[float, float, float, float, float]:
        """[V_k, alpha_k = theta - gamma_k, theta, q, h]: the motion over the ground (the state in still air)."""
        return self.state if self.wind_model is None else self._inertial

    def wind_stats(self) -> dict | None:
        """What the wind model flew (:meth:`WindModel.stats`), None without a wind."""
        return None if self.wind_model is None else self.wind_model.stats()

    # --- sensors --------------------------------------------------------
    def sensed_state(self) -> tuple[float, float, float, float, float]:
        """``sample().state`` (the sensors' [V, alpha, theta, q, h]) without building the rest of the
        SimState: what an in-process flight feeds its controller every step (~0.3 instead of ~10 us)."""
        c = self._compiled
        if c is None:
            (V, alpha, theta, q, h), (nV, na, nt, nq, nh) = self.state, self._sensor_noise
        else:
            (V, alpha, theta, q, h), (nV, na, nt, nq, nh) = c.get_state(), c.get_noise()
        return (V + nV, alpha + na, theta + nt, q + nq, h + nh)

    def truth(self) -> tuple[int, tuple, float, ActuatorCommand, ActuatorCommand, WindSample | None]:
        """This step's truth-log record: (time_us, state, track_m, applied, demand, wind_sample), in one call."""
        c = self._compiled
        if c is None:
            return self.time_us, self.state, self.track_m, self.applied, self.demand, self.wind_sample
        state, _, applied, _, track = c.held()
        return self.steps * self._step_us, state, track, applied, self.demand, c.get_wind_sample()

    def frames_ready(self) -> None:
        """A plant that will send its state (the sim-link server): load the state frames' kernel now, on a
        thread, not in the first step."""
        if self._compiled is not None:
            self._compiled.frames_ready()

    def state_datagram(self, mav, identity: bytes = b"") -> bytes:
        """The step's sim-link datagram: ``identity`` (a packed HEARTBEAT, or b"") then the three state frames,
        byte for byte ``b"".join(encode_state(mav, self.sample(), identity))``; on the compiled path with the
        precompiled codec, from one kernel call that builds no SimState."""
        if self._compiled is not None and fast_codec(mav):
            return identity + self._compiled.state_frames(self, mav.seq, mav.srcSystem, mav.srcComponent)
        return b"".join(encode_state(mav, self.sample(), identity))

    def sample(self) -> SimState:
        """Sensor view of the current state (noise included) for the sim link: the pitot and the vane
        read the air-relative V and alpha, the GPS velocity is the inertial one."""
        if self._compiled is not None:  # the same numbers from the kernel
            return self._compiled.sample(self)
        s = self.settings
        V, alpha, theta, q, h = self.state
        V_k, alpha_k = self.inertial_state[:2]
        nV, na, nt, nq, nh = self._sensor_noise
        u = self.applied
        rho, _ = atmosphere(self.airframe, h)
        lat, lon = latlon_on_track(s.home_lat_deg, s.home_lon_deg, self.track_m, s.heading_rad)
        known = (
            u.elevator_rad if math.isfinite(u.elevator_rad) else 0.0,
            u.throttle_pct if math.isfinite(u.throttle_pct) else 0.0,
        )
        return SimState(
            time_us=self.time_us,
            airspeed_m_s=V + nV,
            alpha_rad=alpha + na,
            theta_rad=theta + nt,
            q_rad_s=q + nq,
            alt_m=h + nh,
            heading_rad=s.heading_rad,
            lat_deg=lat,
            lon_deg=lon,
            vel_ned_m_s=state_velocity_ned(V_k, theta - alpha_k, s.heading_rad),
            accel_body_m_s2=specific_force_body(self.airframe, self.state, *known, u.xi),
            ind_airspeed_m_s=indicated_airspeed_m_s(V, rho),
            actuators=ActuatorCommand(known[0], known[1], u.xi),
        )
