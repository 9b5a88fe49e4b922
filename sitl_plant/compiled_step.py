"""The plant's step on the compiled kernels (:mod:`morph_core.kernels.physics`, in a wind
:mod:`morph_core.kernels.wind`): bit for bit in still air, to rounding in a wind (``math.hypot``).

:class:`CompiledStep` keeps the numbers the kernel works on in one float buffer and the
plant's attributes (``state``, ``track_m``, ``actuators``, ``applied``) as the same values:
it reloads an attribute into the buffer only when the plant holds another value (state,
track) or object (actuators, demand) than the one it last wrote or read (so code that sets
``plant.state`` keeps working), and writes the results back as the plant's usual types
(tuples of floats, :class:`ActuatorCommand`).

Noise: the kernel is handed numpy's normal deviates, drawn from the plant's generator in
blocks of ``DRAW_BLOCK`` steps; a block of k x 8 draws is the same stream as k draws of 8,
so a seed gives the same applied positions and sensor noise as the step by step draws.
(Only the generator's position after the flight differs: up to a block ahead.) The turbulence's
deviates come from the wind model's own generator in its own blocks, as on the Python path.

In a wind the buffer's state slots hold the inertial state (``Plant._inertial``) and the wind
model's arrays the air-relative one (``Plant.state``) and the wind sample: one kernel call moves
the actuators, integrates, moves the wind on and gives the air-relative state.
"""

from __future__ import annotations

import math

import numpy as np

from morph_core.kernels import Preload
from morph_core.kernels import state_frames as kf
from morph_core.kernels import wind as kw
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
    W_NEXT,
    W_NOISE,
    W_POS,
    W_Y,
    new_buffer,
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
        self.wind = plant.wind_model
        self._sync(plant)
        self.airframe_c = self.buf[B_AIRFRAME:B_ACTUATOR]
        self.io = np.zeros(N_IO)  # sensors(): the home and heading in, the outputs out
        self.io[IO_HOME_LAT], self.io[IO_HOME_LON], self.io[IO_HEADING] = s.home_lat_deg, s.home_lon_deg, s.heading_rad
        V, alpha, theta, q, h = plant.state  # on copies of the buffers holding the initial state
        calls = [
            (step, (self.buf, 0)),
            (sensors, (self.airframe_c, self.io, V, alpha, theta, q, h, V, alpha, 0.0, 0.0, 0.0, 0.2)),
        ]
        # the state frames (state_frames): the output and scratch arrays, reused every step
        f = self.frames = kf.new_work()
        self._frame_args = (f["out"], f["pay"], f["values"], f["slots"], f["heads"], f["bounds"])
        sensed = (V, alpha, theta, q, h, V, alpha, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2)
        calls.append((kf.plant_state, (*self._frame_args, 0, 1, 1, self.airframe_c, self.io, 0, *sensed)))
        if self.wind is not None:
            wc, ws, gusts = self.wind.compiled
            calls.append((kw.plant_step, (self.buf, 0, wc, ws, gusts, self.wind.noise, 0, V, h)))
        self._loading: Preload | None = Preload(*calls)

    def loaded(self) -> None:
        """Wait until the kernel is loaded (the first step does; a real-time clock should start after)."""
        if self._loading is not None:
            self._loading.wait()
            self._loading = None

    def _sync(self, plant) -> None:
        """Reload what the plant holds now where it is not what this object last wrote or read."""
        w = self.w
        held = plant.state if plant.wind_model is None else plant._inertial  # what the state slots hold
        if held != self._state or plant.track_m != self._track:
            w[W_Y : W_Y + 5] = held
            w[W_Y + 5] = plant.track_m
            self._state, self._track = held, plant.track_m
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
        wind = self.wind
        if wind is None:
            ok = step(self.buf, row)
        else:
            wind.refill()
            wc, ws, gusts = wind.compiled
            ok = kw.plant_step(self.buf, row, wc, ws, gusts, wind.noise, plant.steps, plant.state[0], plant.state[4])
        v = self.w.tolist()
        pos = actuator_command(v[W_POS], v[W_POS + 1], v[W_POS + 2])
        plant.actuators = self._pos = pos
        if self.noisy:
            plant.applied = actuator_command(v[W_APPLIED], v[W_APPLIED + 1], v[W_APPLIED + 2])
            plant._sensor_noise = tuple(v[W_NOISE : W_NOISE + 5])
        else:
            plant.applied = pos
        if not ok:
            raise diverged(plant.time_us, v[W_NEXT : W_NEXT + 6])
        if wind is None:
            plant.state = self._state = tuple(v[W_Y : W_Y + 5])
            plant.track_m = self._track = v[W_Y + 5]
        else:
            y = v[W_NEXT : W_NEXT + 6]
            vx, vz = wind.compiled[1][kw.WS_VELOCITY : kw.WS_VELOCITY + 2].tolist()
            air = (math.hypot(vx, vz), y[2] - math.atan2(vz, vx), y[2], y[3], y[4])  # relative_state's
            plant._check((*air, y[5]))
            self.w[W_Y : W_Y + 6] = y
            plant._inertial = self._state = tuple(y[:5])
            plant.state, plant.track_m, plant.wind_sample = air, y[5], wind.last_sample()
            self._track = y[5]
        plant.steps += 1

    def sample(self, plant) -> SimState:
        """``Plant.sample`` with its derived sensors (position, velocity, specific force, indicated
        airspeed) from the kernel (:func:`morph_core.kernels.physics.sensors`), bit for bit: the pitot
        and the vane read the air-relative state, the velocity is the inertial one."""
        if self._loading is not None:
            self.loaded()
        s = plant.settings
        V, alpha, theta, q, h = plant.state
        nV, na, nt, nq, nh = plant._sensor_noise
        u = plant.applied
        de = u.elevator_rad if math.isfinite(u.elevator_rad) else 0.0
        thr = u.throttle_pct if math.isfinite(u.throttle_pct) else 0.0
        V_k, alpha_k = (V, alpha) if self.wind is None else plant._inertial[:2]
        sensors(self.airframe_c, self.io, V, alpha, theta, q, h, V_k, alpha_k, plant.track_m, de, thr, u.xi)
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

    def state_frames(self, plant, seq: int, system_id: int, component_id: int) -> bytes:
        """The three state frames of ``encode_state(mav, plant.sample())``, byte for byte, from one kernel
        call (:mod:`morph_core.kernels.state_frames`): no SimState is built."""
        if self._loading is not None:
            self.loaded()
        V, alpha, theta, q, h = plant.state
        nV, na, nt, nq, nh = plant._sensor_noise
        u = plant.applied
        V_k, alpha_k = (V, alpha) if self.wind is None else plant._inertial[:2]
        n = kf.plant_state(
            *self._frame_args, seq, system_id, component_id, self.airframe_c, self.io, plant.time_us,
            V, alpha, theta, q, h, V_k, alpha_k, plant.track_m, nV, na, nt, nq, nh,
            u.elevator_rad, u.throttle_pct, u.xi,
        )  # fmt: skip
        return self.frames["out"][:n].tobytes()
