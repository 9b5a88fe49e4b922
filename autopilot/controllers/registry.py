"""The controller registry: a spec names a factory, and a factory makes a controller from a context.

A spec is one of

- a built-in name (``lqr_span_input``, ...: :data:`autopilot.params.CONTROLLERS`, each also a CTRL_TYPE value);
- the name of an entry point in the ``morph_sitl.controllers`` group of an installed distribution;
- ``package.module:Attribute`` (importable from ``sys.path``) or ``path/to/file.py:Attribute`` (loaded from
  the file, nothing installed).

The attribute is a class whose constructor takes the :class:`ControllerContext`, or any callable taking
the context and returning a controller. Whatever it makes must implement
:class:`autopilot.controllers.Controller` (checked once, here). The vehicle, the benchmarks and the
campaigns build every controller through :func:`build` (a spec) or :func:`controller_for_params` (what
CTRL_TYPE selects), so an outside controller is flown exactly as a built-in one.

CTRL_TYPE is an integer parameter: the built-ins are 0.., and :data:`EXTERNAL_CTRL_TYPE` (-1) selects the
controller named at start (``morph-autopilot --controller SPEC``); with none named it is an error.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from morph_core.errors import ConfigurationError, ControllerSpecError, ModelUnusableError, MorphError

from ..params import CONTROLLERS, EXTERNAL_CTRL_TYPE
from .base import ActuatorLimits, Controller, missing_members

if TYPE_CHECKING:  # the trim sources (numpy, scipy) load when a controller is built, not when a spec is resolved
    from morph_core.airframe import Airframe

    from ..trim_cache import TrimSource

ENTRY_POINT_GROUP = "morph_sitl.controllers"


@dataclass(frozen=True)
class ControllerContext:
    """What a factory may build a controller from.

    ``param(name)`` reads a vehicle parameter (SI, :data:`autopilot.params.SPECS`); ``trims`` is the
    autopilot's airframe file's trim source; ``model`` the learned model (LearnedModel) or None;
    ``limits`` the actuators' travel and the span's rate and lag the designs take (:class:`ActuatorLimits`);
    ``span_now`` the span's measured position when the controller is built (None: unknown, the design's trim
    span), so a design that keeps the span as a state starts where the wing is. Outside controllers may read
    the parameters they share with the built-ins (the GAME_ weights, GAME_XI_E, ...) and ignore the rest.
    """

    param: Callable[[str], float]
    trims: TrimSource
    model: object | None = None
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)
    span_now: float | None = None

    @classmethod
    def from_params(
        cls, param: Callable[[str], float], airframe: Airframe | TrimSource, model=None, span_now: float | None = None
    ) -> ControllerContext:
        """The context of a vehicle with these parameters, this airframe (or its trim source) and model."""
        from morph_core.airframe import Airframe

        from ..trim_cache import TrimCache

        trims = TrimCache(airframe) if isinstance(airframe, Airframe) else airframe
        if span_now is not None and not (math.isfinite(span_now) and 0.0 <= span_now <= 1.0):
            span_now = None  # a position the sensor cannot mean: the trim's span instead
        return cls(param, trims, model, ActuatorLimits.from_params(param), span_now)

    @property
    def airframe(self) -> Airframe:
        return self.trims.airframe

    def learned_trims(self) -> TrimSource:
        """The learned model's own trims (the airframe file's when there is no model)."""
        from ..learned_trim import LearnedTrimCache

        return self.trims if self.model is None else LearnedTrimCache(self.model, self.trims.airframe)

    def model_trims(self) -> TrimSource:
        """The trims of controllers that fly the learned model: TRIM_SRC 1 the model's own, 0 the file's."""
        from ..trim_cache import TRIM_SOURCES

        return self.learned_trims() if TRIM_SOURCES[int(self.param("TRIM_SRC"))] == "learned" else self.trims

    def require_model(self, who: str):
        """The learned model, or ModelUnusableError naming ``who`` needs one."""
        if self.model is None:
            raise ModelUnusableError(f"{who} needs a learned model (bundle)")
        return self.model


Factory = Callable[[ControllerContext], Controller]


@dataclass(frozen=True)
class Registration:
    """A resolved spec: ``spec`` names it again (in a child process too), ``origin`` says where it came from,
    ``ctrl_type`` is the CTRL_TYPE value of a built-in (None for an outside controller)."""

    spec: str
    factory: Factory
    origin: str
    ctrl_type: int | None = None


class ControllerRegistry:
    """Names to factories, and the resolution of every other kind of spec (module docstring)."""

    def __init__(self) -> None:
        self._by_name: dict[str, Registration] = {}

    def register(
        self, name: str, factory: Factory, *, ctrl_type: int | None = None, origin: str = "registered"
    ) -> Registration:
        """Make ``name`` a spec of ``factory``; a name is registered once."""
        if not name or ":" in name or name in self._by_name:
            raise ConfigurationError(f"cannot register a controller as {name!r}: empty, with ':' or taken")
        reg = Registration(name, factory, origin, ctrl_type)
        self._by_name[name] = reg
        return reg

    def names(self) -> tuple[str, ...]:
        """The registered names (the built-ins first)."""
        return tuple(self._by_name)

    @staticmethod
    def entry_point_names() -> tuple[str, ...]:
        return tuple(sorted(ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)))

    def for_ctrl_type(self, value: int) -> Registration:
        """The built-in CTRL_TYPE ``value`` selects."""
        for reg in self._by_name.values():
            if reg.ctrl_type == value:
                return reg
        raise ConfigurationError(f"CTRL_TYPE {value} selects no built-in controller")

    def resolve(self, spec: str) -> Registration:
        """The registration ``spec`` names; ControllerSpecError (one line) when it names none."""
        if not isinstance(spec, str) or not spec.strip():
            raise ControllerSpecError("empty controller spec")
        spec = spec.strip()
        if spec in self._by_name:
            return self._by_name[spec]
        if ":" in spec:
            return _from_path(spec)
        found = [ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == spec]
        if found:
            return _from_entry_point(found[0])
        installed = ", ".join(self.entry_point_names()) or "none installed"
        raise ControllerSpecError(
            f"unknown controller {spec!r}: not a built-in ({', '.join(self._by_name)}), "
            f"no {ENTRY_POINT_GROUP} entry point of that name ({installed}), "
            "nor module:Class or FILE.py:Class"
        )

    def build(self, spec: str | Registration, context: ControllerContext) -> Controller:
        """The controller ``spec`` names, made from ``context`` and checked against the protocol.

        A MorphError of the factory (no trim, no model, bad weights) passes unchanged; any other exception
        of outside code becomes a ControllerSpecError, so a caller handles one family of errors."""
        reg = spec if isinstance(spec, Registration) else self.resolve(spec)
        try:
            controller = reg.factory(context)
        except MorphError:
            raise
        except Exception as exc:
            raise ControllerSpecError(f"controller {reg.spec}: building it raised {type(exc).__name__}: {exc}") from exc
        missing = missing_members(controller)
        if missing:
            raise ControllerSpecError(
                f"controller {reg.spec} made a {type(controller).__name__}, which is not a "
                f"controller: it lacks {', '.join(missing)}"
            )
        return controller

    def for_params(self, context: ControllerContext, external: Registration | None = None) -> Controller:
        """What CTRL_TYPE selects: a built-in, or with -1 ``external`` (the controller named at start)."""
        value = int(context.param("CTRL_TYPE"))
        if value == EXTERNAL_CTRL_TYPE:
            if external is None:
                raise ConfigurationError(
                    f"CTRL_TYPE {EXTERNAL_CTRL_TYPE} flies the controller named at start "
                    "(morph-autopilot --controller SPEC), and none was named"
                )
            return self.build(external, context)
        return self.build(self.for_ctrl_type(value), context)


def _check_factory(obj, spec: str) -> None:
    if isinstance(obj, type):
        missing = missing_members(obj)
        if missing:
            raise ControllerSpecError(f"{spec} is not a controller: the class lacks {', '.join(missing)}")
    elif not callable(obj):
        raise ControllerSpecError(f"{spec} is not a controller: a {type(obj).__name__}, neither a class nor a factory")


def _from_path(spec: str) -> Registration:
    """``module:Attribute`` or ``FILE.py:Attribute``; a relative file is taken from the working directory."""
    where, _, attribute = spec.rpartition(":")
    if not where or not attribute:
        raise ControllerSpecError(f"controller spec {spec!r}: give module:Class or FILE.py:Class")
    if where.endswith(".py"):
        path = Path(where).expanduser().resolve()
        module = _load_file(path, spec)
        canonical = f"{path}:{attribute}"
    else:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as exc:
            raise ControllerSpecError(f"controller spec {spec!r}: no module named {exc.name!r}") from None
        except Exception as exc:
            raise ControllerSpecError(
                f"controller spec {spec!r}: importing {where} raised {type(exc).__name__}: {exc}"
            ) from None
        canonical = spec
    obj = module
    try:
        for part in attribute.split("."):
            obj = getattr(obj, part)  # a module's attribute: what the spec names
    except AttributeError:
        raise ControllerSpecError(f"controller spec {spec!r}: {where} has no {attribute!r}") from None
    _check_factory(obj, spec)
    return Registration(canonical, obj, f"module {where}")


def _load_file(path: Path, spec: str):
    if not path.is_file():
        raise ControllerSpecError(f"controller spec {spec!r}: no file {path}")
    name = f"morph_sitl_controller_{path.stem}"
    loaded = sys.modules.get(name)
    if loaded is not None and getattr(loaded, "__file__", None) == str(path):
        return loaded  # resolved before (a launcher checks a spec, then passes it on)
    loader_spec = importlib.util.spec_from_file_location(name, path)
    assert loader_spec is not None and loader_spec.loader is not None  # a .py file that exists
    module = importlib.util.module_from_spec(loader_spec)
    sys.modules[name] = module  # dataclasses and pickling look their module up by name
    try:
        loader_spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[name]
        raise ControllerSpecError(
            f"controller spec {spec!r}: running {path} raised {type(exc).__name__}: {exc}"
        ) from None
    return module


def _from_entry_point(ep: importlib.metadata.EntryPoint) -> Registration:
    try:
        obj = ep.load()
    except Exception as exc:
        raise ControllerSpecError(
            f"entry point {ep.name} ({ep.value}) does not load: {type(exc).__name__}: {exc}"
        ) from None
    _check_factory(obj, f"entry point {ep.name} ({ep.value})")
    dist = ep.dist.name if ep.dist is not None else "an installed distribution"
    return Registration(ep.name, obj, f"entry point of {dist}")


def _builtin_registry() -> ControllerRegistry:
    from .builtin import BUILTINS

    registry = ControllerRegistry()
    for name in CONTROLLERS:
        registry.register(name, BUILTINS[name], ctrl_type=CONTROLLERS.index(name), origin="built-in")
    return registry


#: the registry everything builds through: the built-ins under their CTRL_TYPE names
REGISTRY = _builtin_registry()
register = REGISTRY.register
resolve = REGISTRY.resolve
build = REGISTRY.build
controller_for_params = REGISTRY.for_params


def controller_spec(text: str) -> str:
    """argparse ``type=`` for a controller spec: it resolved (its canonical form), else a one-line usage error."""
    try:
        return resolve(text).spec
    except ControllerSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_controller(
    params, trims: TrimSource, model=None, external: Registration | None = None, span_now: float | None = None
) -> Controller:
    """The CTRL_TYPE controller of a ParamStore (or anything with ``get``), on these trims and model, the span
    measured at ``span_now`` (None: unknown)."""
    return controller_for_params(ControllerContext.from_params(params.get, trims, model, span_now), external)
