"""The plant's step on the compiled kernels (:mod:`morph_core.kernels.physics`, in a wind
:mod:`morph_core.kernels.wind`): bit for bit in still air, to rounding in a wind (``math.hypot``).

:class:`CompiledStep` keeps the numbers the kernel works on in one float buffer, and the plant's
attributes (``state``, ``track_m``, ``actuators``, ``applied``, the sensor noise, in a wind the inertial
state and the wind sample) are held by it: ``Plant``'s properties read them, built from the buffer as the
plant's usual types (tuples of floats, :class:`ActuatorCommand`) the first time one is read after a step,
and write a value set from outside into the buffer at once (so code that sets ``plant.state`` keeps
working). The demand is reloaded when the plant holds another object than the one last loaded.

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
from morph_core.simlink import ActuatorCommand, SimState, actuator_command

from .plant import diverged


class CompiledStep:
    """One plant's physics step on the kernel: :meth:`step` does what ``Plant.step`` does.

    The plant's attributes ``state``, ``track_m``, ``actuators``, ``applied``, ``_sensor_noise``,
    ``_inertial`` and ``wind_sample`` are the values held here (``Plant``'s properties read and write
    them): a value the kernel wrote is built as the plant's usual type (tuples of floats,
    :class:`ActuatorCommand`, :class:`WindSample`) when it is first read after a step, from one
    ``tolist`` of the work vector, and a value set from outside is written into the buffer at once, so
    the next step starts from it. A step that nobody reads builds no Python object. In a wind the
    air-relative state is built every step: the next one needs its airspeed and altitude."""

    def __init__(self, plant):
        s = plant.settings
        self.buf = new_buffer(plant.airframe, s.actuators, s.noise, s.xi_fixed, s.step_s)
        self.w = self.buf[B_WORK : B_WORK + N_WORK]
        self.draws = self.buf[B_DRAWS : B_DRAWS + DRAW_BLOCK * N_DRAWS]
        self.noisy = bool(plant._noisy)
        self._row = DRAW_BLOCK
        self.wind = plant.wind_model
        # the values held (None: the kernel's, not built since the last step), from the plant's initial ones
        self._v: list[float] | None = None  # the work vector as floats, once per step when read
        self.state = self.inertial = self.track = self.pos = self.applied = self.noise = None
        self.wind_sample = plant.wind_sample
        self.set_state(plant.state)
        self.set_inertial(plant.inertial_state)
        self.set_track(plant.track_m)
        self.set_actuators(plant.actuators)
        self.applied, self.noise = plant.applied, plant._sensor_noise
        self._demand = None
        self._load_demand(plant.demand)
        self.airframe_c = self.buf[B_AIRFRAME:B_ACTUATOR]
        self.io = np.zeros(N_IO)  # sensors(): the home and heading in, the outputs out
        self.io[IO_HOME_LAT], self.io[IO_HOME_LON], self.io[IO_HEADING] = s.home_lat_deg, s.home_lon_deg, s.heading_rad
        V, alpha, theta, q, h = plant.state  # on copies of the buffers holding the initial state
        calls = [
            (step, (self.buf, 0)),
            (sensors, (self.airframe_c, self.io, V, alpha, theta, q, h, V, alpha, 0.0, 0.0, 0.0, 0.2)),
        ]
        # the state frames (state_frames): made by the first state_frames call, or loaded ahead by frames_ready
        self._frame_args: tuple | None = None
        self._frames_loading: Preload | None = None
        if self.wind is not None:
            wc, ws, gusts = self.wind.compiled
            calls.append((kw.plant_step, (self.buf, 0, wc, ws, gusts, self.wind.noise, 0, V, h)))
        self._loading: Preload | None = Preload(*calls)

    def loaded(self) -> None:
        """Wait until the kernel is loaded (the first step does; a real-time clock should start after)."""
        if self._loading is not None:
            self._loading.wait()
            self._loading = None

    # --- the values held, as the plant's properties read and set them ---------------------------------
    def _values(self) -> list[float]:
        v = self._v
        if v is None:
            v = self._v = self.w.tolist()
        return v

    def get_state(self) -> tuple[float, float, float, float, float]:
        state = self.state
        if state is None:  # still air: the state slots
            V, alpha, theta, q, h = self._values()[W_Y : W_Y + 5]
            state = self.state = (V, alpha, theta, q, h)
        return state

    def set_state(self, value) -> None:
        self.state = tuple(value)
        if self.wind is None:  # in a wind the state slots hold the inertial state (set_inertial)
            self.w[W_Y : W_Y + 5] = value
            self._v = None

    def get_inertial(self) -> tuple[float, float, float, float, float]:
        if self.wind is None:
            return self.get_state()
        assert self.inertial is not None  # in a wind always built
        return self.inertial

    def set_inertial(self, value) -> None:
        if self.wind is None:
            self.set_state(value)
            return
        self.inertial = tuple(value)
        self.w[W_Y : W_Y + 5] = value
        self._v = None

    def get_track(self) -> float:
        if self.track is None:
            self.track = self._values()[W_Y + 5]
        return self.track

    def set_track(self, value: float) -> None:
        self.track = value
        self.w[W_Y + 5] = value
        self._v = None

    def get_actuators(self) -> ActuatorCommand:
        if self.pos is None:
            v = self._values()
            self.pos = actuator_command(v[W_POS], v[W_POS + 1], v[W_POS + 2])
        return self.pos

    def set_actuators(self, a: ActuatorCommand) -> None:
        self.pos = a
        w = self.w
        w[W_POS], w[W_POS + 1], w[W_POS + 2] = a.elevator_rad, a.throttle_pct, a.xi
        self._v = None

    def get_applied(self) -> ActuatorCommand:
        if self.applied is None:
            if self.noisy:
                v = self._values()
                self.applied = actuator_command(v[W_APPLIED], v[W_APPLIED + 1], v[W_APPLIED + 2])
            else:
                self.applied = self.get_actuators()
        return self.applied

    def set_applied(self, a: ActuatorCommand) -> None:  # what sample() reports until the next step
        self.applied = a

    def set_noise(self, value) -> None:  # likewise
        self.noise = tuple(value)

    def set_wind_sample(self, value) -> None:
        self.wind_sample = value

    def get_noise(self) -> tuple[float, float, float, float, float]:
        if self.noise is None:
            self.noise = tuple(self._values()[W_NOISE : W_NOISE + 5])
        return self.noise

    def get_wind_sample(self):
        if self.wind_sample is None and self.wind is not None:
            self.wind_sample = self.wind.last_sample()
        return self.wind_sample

    def _load_demand(self, d: ActuatorCommand) -> None:
        w = self.w
        w[W_DEMAND], w[W_DEMAND + 1], w[W_DEMAND + 2] = d.elevator_rad, d.throttle_pct, d.xi
        self._demand = d

    # --- the step -------------------------------------------------------------------------------------
    def step(self, plant) -> None:
        """Move the actuators (``plant.actuators``, ``applied``, the sensor noise), integrate, and
        set ``plant.state``, ``track_m`` and ``steps``; raise PlantDiverged outside the domain."""
        if self._loading is not None:
            self.loaded()
        if plant.demand is not self._demand:
            self._load_demand(plant.demand)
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
            air = self.state  # in a wind always built: the step flies at its airspeed and altitude
            assert air is not None
            ok = kw.plant_step(self.buf, row, wc, ws, gusts, wind.noise, plant.steps, air[0], air[4])
        # the actuators moved whatever the outcome: built when read
        self._v = None
        self.pos = self.applied = None
        if self.noisy:
            self.noise = None
        if not ok:
            v = self._values()
            raise diverged(plant.time_us, v[W_NEXT : W_NEXT + 6])
        if wind is None:
            self.state = self.track = None
        else:
            v = self._values()
            y = v[W_NEXT : W_NEXT + 6]
            vx, vz = wind.compiled[1][kw.WS_VELOCITY : kw.WS_VELOCITY + 2].tolist()
            air = (math.hypot(vx, vz), y[2] - math.atan2(vz, vx), y[2], y[3], y[4])  # relative_state's
            plant._check((*air, y[5]))
            self.w[W_Y : W_Y + 6] = y
            v[W_Y : W_Y + 6] = y
            self.inertial, self.state, self.track = tuple(y[:5]), air, y[5]
            self.wind_sample = None
        plant.steps += 1

    def held(self):
        """The values the plant's properties give, built now (state, noise, applied, inertial state, track)."""
        return self.get_state(), self.get_noise(), self.get_applied(), self.get_inertial(), self.get_track()

    def sample(self, plant) -> SimState:
        """``Plant.sample`` with its derived sensors (position, velocity, specific force, indicated
        airspeed) from the kernel (:func:`morph_core.kernels.physics.sensors`), bit for bit: the pitot
        and the vane read the air-relative state, the velocity is the inertial one."""
        if self._loading is not None:
            self.loaded()
        s = plant.settings
        (V, alpha, theta, q, h), (nV, na, nt, nq, nh), u, inertial, track = self.held()
        de = u.elevator_rad if math.isfinite(u.elevator_rad) else 0.0
        thr = u.throttle_pct if math.isfinite(u.throttle_pct) else 0.0
        sensors(self.airframe_c, self.io, V, alpha, theta, q, h, inertial[0], inertial[1], track, de, thr, u.xi)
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

    def frames_ready(self) -> None:
        """Load the state frames' kernel on a thread now (a plant that sends its state: the server)."""
        if self._frame_args is None:
            f = kf.new_work()
            self._frame_args = (f["out"], f["pay"], f["values"], f["slots"], f["heads"], f["bounds"])
            V, alpha, theta, q, h = self.get_state()
            sensed = (V, alpha, theta, q, h, V, alpha, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2)
            call = (kf.plant_state, (*self._frame_args, 0, 1, 1, self.airframe_c, self.io, 0, *sensed))
            self._frames_loading = Preload(call)

    def state_frames(self, plant, seq: int, system_id: int, component_id: int) -> bytes:
        """The three state frames of ``encode_state(mav, plant.sample())``, byte for byte, from one kernel
        call (:mod:`morph_core.kernels.state_frames`): no SimState is built."""
        if self._loading is not None:
            self.loaded()
        if self._frame_args is None:
            self.frames_ready()
        if self._frames_loading is not None:
            self._frames_loading.wait()
            self._frames_loading = None
        assert self._frame_args is not None  # frames_ready made them
        out, pay, values, slots, heads, bounds = self._frame_args
        (V, alpha, theta, q, h), (nV, na, nt, nq, nh), u, inertial, track = self.held()
        n = kf.plant_state(
            out, pay, values, slots, heads, bounds, seq, system_id, component_id,
            self.airframe_c, self.io, plant.time_us,
            V, alpha, theta, q, h, inertial[0], inertial[1], track, nV, na, nt, nq, nh,
            u.elevator_rad, u.throttle_pct, u.xi,
        )  # fmt: skip
        return out[:n].tobytes()
