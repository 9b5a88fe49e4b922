"""The actuator monitor: a jammed span is found (once, STATUSTEXT + ACT_STATE), a healthy rate-limited span and a
noisy one are not, a slow span is measured, hostile positions (NaN/inf) neither crash nor make a finding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.actuators import STATE_PINNED, STATE_SLOW, STATE_STUCK, ActuatorMonitor
from autopilot.params import ParamStore
from morph_core.simlink import ActuatorCommand

DT = 0.01


class _Rig:
    def __init__(self):
        self.params = ParamStore(None)
        self.said: list[str] = []
        self.holds: list = []
        self.mon = ActuatorMonitor(self.params, lambda sev, text: self.said.append(text), self.holds.append)

    def fly(self, seconds, span_cmd, plant, t0=0.0, noise=0.0, seed=0, elev=0.0, thr=50.0):
        """Command span_cmd(t); the plant's span moves by plant(pos, cmd, dt) (returns the new position)."""
        rng = np.random.default_rng(seed)
        pos = getattr(self, "pos", 0.2)
        t = t0
        for _ in range(int(round(seconds / DT))):
            cmd = span_cmd(t)
            if self.mon.probe is not None:
                cmd = self.mon.probe
            pos = plant(pos, cmd, DT)
            meas = pos + (noise * rng.standard_normal() if noise else 0.0)
            self.mon.observe(t, ActuatorCommand(elev, thr, cmd), ActuatorCommand(elev, thr, meas))
            t += DT
        self.pos = pos
        return t


def rate_limited(rate):
    def plant(pos, cmd, dt):
        return pos + max(-rate * dt, min(rate * dt, cmd - pos))

    return plant


def jammed(at):
    return lambda pos, cmd, dt: at


def square(period, lo=0.1, hi=0.9):
    return lambda t: hi if (t // (period / 2)) % 2 == 0 else lo


def test_healthy_rate_limited_span_never_fires():
    rig = _Rig()
    # full-travel steps every 4 s: the command far ahead of a 0.25 /s span the whole time
    rig.fly(60.0, square(8.0), rate_limited(0.25))
    assert rig.said == [] and rig.params.get("ACT_STATE") == 0 and rig.holds == []


def test_healthy_span_with_noise_never_fires():
    rig = _Rig()
    rig.fly(60.0, square(6.0), rate_limited(0.25), noise=0.02)
    rig2 = _Rig()
    rig2.fly(60.0, lambda t: 0.5 + 0.4 * math.sin(t), rate_limited(0.25), noise=0.3 * 0.1, seed=3)
    assert rig.said == [] and rig2.said == []


def test_jammed_span_is_found_once_and_held():
    rig = _Rig()
    t = rig.fly(30.0, square(8.0), jammed(0.2))
    assert rig.params.get("ACT_STATE") == STATE_STUCK
    assert rig.params.get("ACT_SPAN_HELD") == pytest.approx(0.2, abs=1e-3)
    assert rig.holds[0] == pytest.approx(0.2, abs=1e-3) and len(rig.holds) == 1
    assert sum("stuck" in s for s in rig.said) == 1
    # the span frees: the next probe sees it follow, the hold and the bit are cleared
    rig.fly(25.0, lambda t: 0.2, rate_limited(0.25), t0=t)
    assert rig.params.get("ACT_STATE") == 0 and rig.params.get("ACT_SPAN_HELD") == -1
    assert rig.holds[-1] is None and any("follows again" in s for s in rig.said)


def test_jam_found_quickly():
    rig = _Rig()
    rig.pos = 0.2
    rig.fly(2.0, lambda t: 0.8, jammed(0.2))
    assert rig.params.get("ACT_STATE") == STATE_STUCK


def test_slow_span_is_measured():
    rig = _Rig()
    rig.fly(40.0, square(10.0), rate_limited(0.05))
    assert rig.params.get("ACT_STATE") == STATE_SLOW
    assert 0.03 <= rig.params.get("ACT_SPAN_RATE") <= 0.07
    assert sum("slow" in s for s in rig.said) == 1
    # ACT_STATE = 0 clears the finding
    rig.params.set("ACT_STATE", 0)
    assert rig.params.get("ACT_SPAN_RATE") == 0 and rig.params.get("ACT_STATE") == 0


def test_pin_is_said_once_and_cleared():
    rig = _Rig()
    rig.mon.span_pinned(0.3)
    rig.mon.span_pinned(0.3)
    assert rig.params.get("ACT_STATE") == STATE_PINNED and rig.params.get("ACT_SPAN_HELD") == 0.3
    assert len(rig.said) == 1
    rig.mon.span_pinned(None)
    assert rig.params.get("ACT_STATE") == 0 and rig.params.get("ACT_SPAN_HELD") == -1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e308])
def test_hostile_positions(bad):
    rig = _Rig()
    rng = np.random.default_rng(1)
    t = 0.0
    for k in range(3000):
        meas = bad if rng.random() < 0.3 else 0.2 + 0.25 * min(k * DT, 2.0)
        cmd = bad if rng.random() < 0.05 else 0.7
        rig.mon.observe(
            t if rng.random() > 0.01 else bad, ActuatorCommand(bad, bad, cmd), ActuatorCommand(bad, 50.0, meas)
        )
        t += DT
    state = rig.params.get("ACT_STATE")
    assert math.isfinite(state) and math.isfinite(rig.params.get("ACT_SPAN_HELD"))
    for h in rig.holds:
        assert h is None or math.isfinite(h)


def test_paper_flight_with_the_span_jammed_in_the_plant_is_found_and_flown():
    """bench paper --span-jam 0.2: the plant ignores span commands, nothing tells the autopilot; its monitor
    finds the jam once within a second or two, and lqr_span_input flies the target with the span as it is."""
    import autopilot.actuators as A
    from gcs_tools.bench import paper
    from gcs_tools.scenarios import fly

    said = []
    orig = A.ActuatorMonitor.__init__

    def init(self, params, say, hold):
        orig(self, params, lambda sev, text: (said.append((self._t, text)), say(sev, text)), hold)

    s = paper.paper_scenario("none", 60.0, span_jam=0.2)
    assert s.xi_fixed == 0.2
    try:
        A.ActuatorMonitor.__init__ = init
        r = fly(s, "lqr_span_input", 0)
    finally:
        A.ActuatorMonitor.__init__ = orig
    stuck = [(t, text) for t, text in said if "stuck" in text]
    assert len(stuck) == 1 and stuck[0][0] < 2.0 and "0.20" in stuck[0][1], said
    assert not any("follows again" in text for _, text in said)
    assert r.metrics["failure_reason"] == ""
    assert abs(r.metrics["final_airspeed_error_m_s"]) < 0.05 and abs(r.metrics["final_alt_error_m"]) < 0.1


def test_paper_flight_healthy_span_says_nothing():
    import autopilot.actuators as A
    from gcs_tools.bench import paper
    from gcs_tools.scenarios import fly

    said = []
    orig = A.ActuatorMonitor.__init__

    def init(self, params, say, hold):
        orig(self, params, lambda sev, text: (said.append(text), say(sev, text)), hold)

    try:
        A.ActuatorMonitor.__init__ = init
        fly(paper.paper_scenario("none", 30.0), "lqr_span_input", 0)
    finally:
        A.ActuatorMonitor.__init__ = orig
    assert said == []


def test_span_jam_outside_the_travel_is_refused():
    from gcs_tools.bench import paper

    with pytest.raises(ValueError):
        paper.paper_scenario("none", 60.0, span_jam=1.5)
    with pytest.raises(ValueError):
        paper.paper_scenario("none", 60.0, span_jam=math.nan)
