"""The plant's step on the compiled kernel (:mod:`morph_core.kernels.physics`), bit for bit.

:class:`CompiledStep` keeps the numbers the kernel works on in one float buffer and the
plant's attributes (``state``, ``track_m``, ``actuators``, ``applied``) as the same values:
it reloads an attribute into the buffer only when the plant holds another value (state,
track) or object (actuators, demand) than the one it last wrote or read (so code that sets
``plant.state`` keeps working), and writes the results back as the plant's usual types
(tuples of floats, :class:`ActuatorCommand`).

Noise: the kernel is handed numpy's normal deviates, drawn from the plant's generator in
blocks of ``DRAW_BLOCK`` steps; a block of k x 8 draws is the same stream as k draws of 8,
so a seed gives the same applied positions and sensor noise as the step by step draws.
(Only the generator's position after the flight differs: up to a block ahead.)
"""

from __future__ import annotations

import math

import numpy as np

from morph_core.kernels import Preload
from morph_core.kernels.physics import (
    B_ACTUATOR,
    B_AIRFRAME,
    B_DRAWS,
    B_WORK,
    DRAW_BLOCK,
    IO_HEADING,
    IO_HOME_LAT,
    IO_HOME_LON,
    N_DRAWS,
    N_IO,
    N_WORK,
    W_APPLIED,
    W_DEMAND,
    W_NOISE,
    W_POS,
    W_Y,
    airframe_constants,
    new_buffer,
    rk4_in_wind,
    sensors,
    step,
)
from morph_core.simlink import SimState, actuator_command

from .plant import diverged


class CompiledStep:
    """One plant's physics step on the kernel: :meth:`step` does what ``Plant.step`` does."""

    def __init__(self, plant):
        s = plant.settings
        self.buf = new_buffer(plant.airframe, s.actuators, s.noise, s.xi_fixed, s.step_s)
        self.w = self.buf[B_WORK : B_WORK + N_WORK]
        self.draws = self.buf[B_DRAWS : B_DRAWS + DRAW_BLOCK * N_DRAWS]
        self.noisy = bool(plant._noisy)
        self._row = DRAW_BLOCK
        self._state = self._track = self._pos = self._demand = None  # what was last written or read
        self._sync(plant)
        self.airframe_c = self.buf[B_AIRFRAME:B_ACTUATOR]
        self.io = np.zeros(N_IO)  # sensors(): the home and heading in, the outputs out
        self.io[IO_HOME_LAT], self.io[IO_HOME_LON], self.io[IO_HEADING] = s.home_lat_deg, s.home_lon_deg, s.heading_rad
        V, alpha, theta, q, h = plant.state  # on copies of the buffers holding the initial state
        self._loading = Preload(
            (step, (self.buf, 0)),
            (sensors, (self.airframe_c, self.io, V, alpha, theta, q, h, V, alpha, 0.0, 0.0, 0.0, 0.2)),
        )

    def loaded(self) -> None:
        """Wait until the kernel is loaded (the first step does; a real-time clock should start after)."""
        if self._loading is not None:
            self._loading.wait()
            self._loading = None

    def _sync(self, plant) -> None:
        """Reload what the plant holds now where it is not what this object last wrote or read."""
        w = self.w
        if plant.state != self._state or plant.track_m != self._track:
            w[W_Y : W_Y + 5] = plant.state
            w[W_Y + 5] = plant.track_m
            self._state, self._track = plant.state, plant.track_m
        if plant.actuators is not self._pos:
            a = plant.actuators
            w[W_POS], w[W_POS + 1], w[W_POS + 2] = a.elevator_rad, a.throttle_pct, a.xi
            self._pos = a
        if plant.demand is not self._demand:
            d = plant.demand
            w[W_DEMAND], w[W_DEMAND + 1], w[W_DEMAND + 2] = d.elevator_rad, d.throttle_pct, d.xi
            self._demand = d

    def step(self, plant) -> None:
        """Move the actuators (``plant.actuators``, ``applied``, the sensor noise), integrate, and
        set ``plant.state``, ``track_m`` and ``steps``; raise PlantDiverged outside the domain."""
        if self._loading is not None:
            self.loaded()
        self._sync(plant)
        row = 0
        if self.noisy:
            if self._row >= DRAW_BLOCK:
                plant.rng.standard_normal(out=self.draws)
                self._row = 0
            row = self._row
            self._row += 1
        ok = step(self.buf, row)
        v = self.w.tolist()
        pos = actuator_command(v[W_POS], v[W_POS + 1], v[W_POS + 2])
        plant.actuators = self._pos = pos
        if self.noisy:
            plant.applied = actuator_command(v[W_APPLIED], v[W_APPLIED + 1], v[W_APPLIED + 2])
            plant._sensor_noise = tuple(v[W_NOISE : W_NOISE + 5])
        else:
            plant.applied = pos
        if not ok:
            raise diverged(plant.time_us, v[W_Y + 6 : W_Y + 12])
        plant.state = self._state = tuple(v[W_Y : W_Y + 5])
        plant.track_m = self._track = v[W_Y + 5]
        plant.steps += 1

    def sample(self, plant) -> SimState:
        """``Plant.sample`` with its derived sensors (position, velocity, specific force, indicated
        airspeed) from the kernel (:func:`morph_core.kernels.physics.sensors`), bit for bit. The plant
        takes this path in still air only, where the inertial state is the air-relative one."""
        if self._loading is not None:
            self.loaded()
        s = plant.settings
        V, alpha, theta, q, h = plant.state
        nV, na, nt, nq, nh = plant._sensor_noise
        u = plant.applied
        de = u.elevator_rad if math.isfinite(u.elevator_rad) else 0.0
        thr = u.throttle_pct if math.isfinite(u.throttle_pct) else 0.0
        sensors(self.airframe_c, self.io, V, alpha, theta, q, h, V, alpha, plant.track_m, de, thr, u.xi)
        _, _, _, lat, lon, vn, ve, vd, ax, ay, az, ias = self.io.tolist()
        # SimState(...) equal in every way, filled directly instead of through the frozen dataclass's
        # fourteen object.__setattr__ calls (as actuator_command does)
        out = object.__new__(SimState)
        out.__dict__.update(
            time_us=plant.time_us,
            airspeed_m_s=V + nV,
            alpha_rad=alpha + na,
            theta_rad=theta + nt,
            q_rad_s=q + nq,
            alt_m=h + nh,
            heading_rad=s.heading_rad,
            lat_deg=lat,
            lon_deg=lon,
            vel_ned_m_s=(vn, ve, vd),
            accel_body_m_s2=(ax, ay, az),
            ind_airspeed_m_s=ias,
            actuators=actuator_command(de, thr, u.xi),
            plant=None,
        )
        return out


class WindRk4:
    """The RK4 step of a plant in a wind on the kernel (:func:`morph_core.kernels.physics.rk4_in_wind`):
    the inertial state through the air-relative forces, the wind held over the step. The actuators
    and the wind model (Dryden filters, gusts) stay the plant's Python."""

    def __init__(self, airframe):
        self.c = airframe_constants(airframe)
        self.y = np.zeros(6)
        self.out = np.zeros(6)
        self._loading = Preload(
            (
                rk4_in_wind,
                (self.c, np.array([40.0, 0.1, 0.1, 0.0, 5000.0, 0.0]), 0.0, 50.0, 0.2, 0.0, 0.0, 0.01, self.out),
            )
        )

    def step(self, y, de, thr, xi, wx, wz, dt) -> tuple:
        """y (V_k, alpha_k, theta, q, h, track) after one step of ``dt`` s."""
        if self._loading is not None:
            self._loading.wait()
            self._loading = None
        self.y[:] = y
        rk4_in_wind(self.c, self.y, de, thr, xi, wx, wz, dt, self.out)
        return tuple(self.out.tolist())
