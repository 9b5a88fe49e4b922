"""The controllers a flight can name: the benchmark's rows, and any controller spec of the registry.

A row is a built-in with parameters: every built-in (CTRL_TYPE name) with its
defaults, the ADP's zero start and airframe model, and the fixed-span LQR
designed with J's own weights (``lqr_fixed_span_jw``: Q = Q_u, R = R_u of the
game, the weights of the cost every flight is scored with, beside
``lqr_fixed_span``'s paper weights). Any other spec goes to the controller
registry (:func:`autopilot.controllers.resolve`: an entry point of the
``morph_sitl.controllers`` group, ``module:Class`` or ``FILE.py:Class``) and is
flown with CTRL_TYPE -1. This module is the one place that turns a controller
spec into the vehicle's parameters, for the in-process flight (a
:class:`ParamStore`) and the MAVLink one (``--param`` flags).
"""

from __future__ import annotations

from autopilot.controllers import Registration, resolve
from autopilot.controllers.csdre import GAME_Q, GAME_R
from autopilot.params import CONTROLLERS, EXTERNAL_CTRL_TYPE, ParamError, ParamStore
from morph_core.errors import ControllerSpecError

_LQR_WEIGHTS = ("LQR_Q_V", "LQR_Q_ALPHA", "LQR_Q_THETA", "LQR_Q_Q", "LQR_Q_H", "LQR_R_ELEV", "LQR_R_THR")

# row name -> (CTRL_TYPE name, NAME=VALUE parameters)
CONTROLLER_ROWS: dict[str, tuple[str, tuple[str, ...]]] = {
    **{name: (name, ()) for name in CONTROLLERS},
    "lqr_fixed_span_jw": ("lqr_fixed_span", tuple(f"{p}={v:g}" for p, v in zip(_LQR_WEIGHTS, (*GAME_Q, *GAME_R)))),
    "adp_zero_init": ("adp", ("ADP_INIT=0",)),
    "adp_airframe": ("adp", ("ADP_MODEL=0", "ADP_R_SPAN=30")),
}


def controller_rows() -> tuple[str, ...]:
    return tuple(CONTROLLER_ROWS)


def controller_setup(spec: str) -> tuple[str, tuple[tuple[str, float], ...]]:
    """(controller: a CTRL_TYPE name or a registry spec, ((parameter, value), ...)) of a row or a spec."""
    if spec in CONTROLLER_ROWS:
        name, extra = CONTROLLER_ROWS[spec]
        return name, tuple((item.split("=")[0], float(item.split("=")[1])) for item in extra)
    if not isinstance(spec, str):
        raise ControllerSpecError(f"a controller is a row name or a spec, got {spec!r}")
    try:
        return resolve(spec).spec, ()
    except ControllerSpecError as exc:
        raise ControllerSpecError(
            f"unknown controller {spec!r}: not a row ({', '.join(CONTROLLER_ROWS)}); {exc}"
        ) from None


def outside_controller(spec: str) -> Registration | None:
    """The registration of an outside controller (flown with CTRL_TYPE -1), None for a row or a built-in."""
    name, _ = controller_setup(spec)
    reg = resolve(name)
    return reg if reg.ctrl_type is None else None


def vehicle_params(spec: str, params: dict[str, float]) -> dict[str, float]:
    """Every parameter the vehicle flies ``spec`` with: CTRL_TYPE, the row's, then ``params`` (the scenario's
    and the flight's own); checked against the parameter table."""
    name, extra = controller_setup(spec)
    ctrl_type = CONTROLLERS.index(name) if name in CONTROLLERS else EXTERNAL_CTRL_TYPE
    out = {"CTRL_TYPE": float(ctrl_type), **dict(extra), **params}
    store = ParamStore(None)
    for key, value in out.items():
        try:
            store.check(key, value)
        except ParamError as exc:
            raise ControllerSpecError(f"{spec}: {exc}") from None
    return out


def param_store(values: dict[str, float]) -> ParamStore:
    """An in-memory parameter table holding ``values`` (set before any vehicle listens, so nothing is rebuilt)."""
    store = ParamStore(None)
    for key, value in values.items():
        store.set(key, value)
    return store


def param_flags(values: dict[str, float]) -> list[str]:
    """``values`` as ``morph-autopilot --param NAME=VALUE`` flags (repr: the exact float)."""
    return [a for key, value in values.items() for a in ("--param", f"{key}={value!r}")]
