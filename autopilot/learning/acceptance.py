"""What a model must pass to be flown: the checks the vehicle applies and the learner applies before proposing.

One function, :func:`offline_verdict`, holds every check that needs no flight and no controller, so
the learner never proposes what the vehicle would refuse on these grounds:

1. every float array is bounded: ``|value| <= MAX_ABS_VALUE`` (a trained model's weights are O(1-100),
   its normalization O(5000)); finite but absurd weights (1e30, 1e300) are refused by name;
2. coverage: at least as many spans as the current model, over at least its span range;
3. drift at the trims of the mission envelope (:class:`Envelope`): finite, computed without overflow,
   and within ``DRIFT_BOUNDS`` on V', alpha', q';
4. a stored validation set, if present, is well formed; one must be present if the current model has one;
5. on the CURRENT model's validation set: the candidate's as-flown error at most ``margin`` (relative)
   above the current model's, and above the error the set's own model scored on it (its anchor,
   ``meta.validation.error``), so a chain of updates cannot drift away from it margin by margin; an
   online adaptation (new coefficients, the same basis) judged on the recent flight instead
   (:func:`offline_verdict`'s ``flight_judged``).

The error, here and on the vehicle's recent flight data, is :func:`as_flown_error`: each sample
predicted with a(xi) at its span (and the model's g residual, where the samples carry their inputs),
RMSE per row divided by the current model's output scale, averaged over the rows the current model learns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morph_core.airframe import Airframe
from morph_core.errors import MorphError
from morph_core.trim import linearize

from .bundle import BundleError
from .dataset import row_inputs
from .model import LearnedModel

MAX_ABS_VALUE = 1e6
#: the campaign's envelope (``morph-gcs collect`` flies targets in 35..50 m/s, 4900..5100 m) at the six spans
ENVELOPE_AIRSPEEDS_M_S = (35.0, 40.0, 45.0, 50.0)
ENVELOPE_ALTITUDES_M = (4900.0, 5000.0, 5100.0)
ENVELOPE_SPANS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: |V'| m/s^2, |alpha'| rad/s, |q'| rad/s^2 of the drift at a trim: about 10x what the airframe has there
#: (1.14, 0.035, 1.66), room for an aircraft that differs from its file, none for a broken model
DRIFT_BOUNDS = {0: ("V'", 10.0, "m/s^2"), 1: ("alpha'", 1.0, "rad/s"), 3: ("q'", 10.0, "rad/s^2")}
VALIDATION_KEYS = ("validation.x", "validation.y", "validation.xi")
#: optional: the inputs of the validation samples (``u``; ``u_sf`` those of the specific-force rows), without
#: which a g residual cannot be judged there (sets recorded before the residual existed)
VALIDATION_INPUT_KEYS = ("validation.u", "validation.u_sf")
VALIDATION_PER_SPAN = 2000  # what `morph-gcs train` stores per span
VALIDATION_MAX_SAMPLES = 50_000  # what a bundle may carry at most (about 2 MB in float32)
DEFAULT_MARGIN = 0.1  # MDL_MARGIN's default


@dataclass
class Check:
    """A refusal reason ("" if passed) and the numbers behind it."""

    reason: str = ""
    metrics: dict | None = None

    @property
    def passed(self) -> bool:
        return not self.reason


class Envelope:
    """The airframe's level-flight trims over the envelope grid: states (M, 5) and spans (M,)."""

    def __init__(
        self,
        airframe: Airframe,
        airspeeds_m_s=ENVELOPE_AIRSPEEDS_M_S,
        altitudes_m=ENVELOPE_ALTITUDES_M,
        spans=ENVELOPE_SPANS,
    ):
        states, xis, where = [], [], []
        for v in airspeeds_m_s:
            for h in altitudes_m:
                for xi in spans:
                    try:
                        lin = linearize(airframe, v, h, xi)
                    except MorphError:
                        continue  # no level trim there: nothing to fly at
                    states.append(lin.trim.state)
                    xis.append(xi)
                    where.append((v, h, xi))
        if not states:
            raise MorphError("no level-flight trim anywhere in the model acceptance envelope")
        self.airframe = airframe
        self.x = np.array(states, dtype=float)
        self.xi = np.array(xis, dtype=float)
        self.where = where


def _errstate():
    """Overflow and invalid arithmetic raise (FloatingPointError); underflow to 0 is harmless."""
    return np.errstate(over="raise", invalid="raise", divide="raise", under="ignore")


def check_magnitudes(arrays: dict) -> Check:
    for name in sorted(arrays):
        a = arrays[name]
        if a.dtype.kind == "f" and a.size:
            worst = float(np.max(np.abs(a)))
            if worst > MAX_ABS_VALUE:
                return Check(
                    f"array {name!r} holds {worst:.3g}: beyond the {MAX_ABS_VALUE:g} any trained model "
                    "has (absurd weights)"
                )
    return Check()


def check_coverage(candidate: LearnedModel, current: LearnedModel | None) -> Check:
    if current is None:
        return Check()
    n_new, n_old = len(candidate.xi), len(current.xi)
    lo_new, hi_new = float(candidate.xi.min()), float(candidate.xi.max())
    lo_old, hi_old = float(current.xi.min()), float(current.xi.max())
    metrics = {
        "spans": n_new,
        "current_spans": n_old,
        "span_range": [lo_new, hi_new],
        "current_span_range": [lo_old, hi_old],
    }
    if n_new < n_old:
        return Check(f"covers {n_new} spans, fewer than the current model's {n_old}", metrics)
    if lo_new > lo_old + 1e-9 or hi_new < hi_old - 1e-9:
        return Check(
            f"covers spans {lo_new:g}..{hi_new:g}, narrower than the current model's {lo_old:g}..{hi_old:g}", metrics
        )
    return Check(metrics=metrics)


def check_drift(model: LearnedModel, envelope: Envelope) -> Check:
    try:
        with _errstate():
            f = model.drift(envelope.x, envelope.xi)
    except (FloatingPointError, ValueError, np.linalg.LinAlgError) as exc:
        return Check(f"drift at the envelope's trims overflows ({exc})")
    if not np.all(np.isfinite(f)):
        return Check("drift at the envelope's trims is not finite")
    worst = {}
    for row, (name, bound, unit) in DRIFT_BOUNDS.items():
        k = int(np.argmax(np.abs(f[:, row])))
        value = float(f[k, row])
        worst[name] = abs(value)
        if abs(value) > bound:
            v, h, xi = envelope.where[k]
            return Check(
                f"drift {name} = {value:.3g} {unit} at the trim V = {v:g} m/s, h = {h:g} m, xi = {xi:g}: "
                f"beyond the physical bound {bound:g} {unit}",
                {"drift_max": worst},
            )
    return Check(metrics={"drift_max": worst})


def validation_set(model: LearnedModel) -> dict | None:
    """The model's stored validation set {x (M, 5), y (M, 5), xi (M,)}, or None if it has none.

    Raises MorphError when the arrays are there but malformed."""
    present = [k for k in VALIDATION_KEYS if k in model.arrays]
    if not present:
        return None
    if len(present) != len(VALIDATION_KEYS):
        raise MorphError(f"validation set incomplete: has {present}, needs {list(VALIDATION_KEYS)}")
    x, y, xi = (np.asarray(model.arrays[k]) for k in VALIDATION_KEYS)
    m = len(xi)
    if x.shape != (m, 5) or y.shape != (m, 5) or xi.shape != (m,) or not 1 <= m <= VALIDATION_MAX_SAMPLES:
        raise MorphError(
            f"validation set shapes {x.shape}, {y.shape}, {xi.shape}: need (M, 5), (M, 5), (M,) with "
            f"1 <= M <= {VALIDATION_MAX_SAMPLES}"
        )
    if np.any((xi < 0) | (xi > 1)):
        raise MorphError("validation set spans must lie in [0, 1]")
    out = {"x": x.astype(float), "y": y.astype(float), "xi": xi.astype(float)}
    for key in VALIDATION_INPUT_KEYS:
        if key in model.arrays:
            u = np.asarray(model.arrays[key])
            if u.shape != (m, 2):
                raise MorphError(f"validation set {key} has shape {u.shape}, needs ({m}, 2)")
            out[key.split(".", 1)[1]] = u.astype(float)
    if "u_sf" in out and "u" not in out:
        raise MorphError("validation set has validation.u_sf without validation.u")
    return out


def as_flown_error(
    model: LearnedModel,
    x: np.ndarray,
    xi: np.ndarray,
    y: np.ndarray,
    current: LearnedModel,
    U=None,
    airframe: Airframe | None = None,
) -> float:
    """Mean over the current model's learned rows of RMSE / the current model's output scale; with the
    samples' inputs ``U`` (per row, :func:`.dataset.row_inputs`) and the file ``airframe`` the model's g
    residual is in the prediction."""
    rows = list(current.learned_rows)
    with _errstate():
        err = (model.y_as_flown(x, xi, U, airframe) - y)[:, rows]
        return float(np.mean(np.sqrt((err**2).mean(axis=0)) / current.y_scale))


def compare_errors(
    candidate: LearnedModel,
    current: LearnedModel,
    samples: dict,
    margin: float,
    what: str,
    anchor: float | None = None,
    airframe: Airframe | None = None,
) -> Check:
    """The candidate against the current model on ``samples`` (x, y, xi, and u if recorded): at most
    ``margin`` worse than the current model, and than ``anchor`` (an error recorded earlier on the same
    samples) if given. ``airframe``: the file whose g made y (the g residuals are judged with it)."""
    U = row_inputs(samples) if "u" in samples else None
    try:
        old = as_flown_error(current, samples["x"], samples["xi"], samples["y"], current, U, airframe)
        new = as_flown_error(candidate, samples["x"], samples["xi"], samples["y"], current, U, airframe)
    except (FloatingPointError, ValueError, np.linalg.LinAlgError) as exc:
        return Check(f"could not score the candidate on {what}: {exc}")
    base = old if anchor is None else min(old, anchor)
    metrics = {"samples": int(len(samples["x"])), "current_error": old, "candidate_error": new, "margin": margin}
    if anchor is not None:
        metrics["anchor_error"] = anchor
    if not math.isfinite(new) or new > base * (1.0 + margin):
        against = f"{old:.3g}" + (
            f" (the set's own model: {anchor:.3g})" if anchor is not None and anchor < old else ""
        )
        return Check(f"less accurate on {what}: error {new:.3g} vs {against}, margin {margin:.0%}", metrics)
    return Check(metrics=metrics)


def check_validation(
    candidate: LearnedModel, current: LearnedModel | None, margin: float, airframe: Airframe | None = None
) -> Check:
    try:
        own = validation_set(candidate)
        reference = validation_set(current) if current is not None else None
    except MorphError as exc:
        return Check(str(exc))
    if reference is None:
        return Check()  # an older current bundle without one: nothing to score on
    if own is None:
        return Check("carries no validation set, and the current model has one (it must be copied forward)")
    assert current is not None  # reference is the current model's set
    check = compare_errors(
        candidate,
        current,
        reference,
        margin,
        "the current model's validation set",
        anchor=anchor_error(current),
        airframe=airframe,
    )
    return Check(check.reason, {"validation": check.metrics} if check.metrics else None)


def anchor_error(model: LearnedModel) -> float | None:
    """The error the model that made the validation set scored on it (``meta.validation.error``), if recorded.

    Each candidate is compared with min(this, the current model's error): without the anchor, a chain of
    updates each within the margin of the last could drift without bound from the model that made the set."""
    info = model.meta.get("validation") if isinstance(model.meta, dict) else None
    value = info.get("error") if isinstance(info, dict) else None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
        return float(value)
    return None


def candidate_model(meta: dict, arrays: dict, digest: str = "") -> LearnedModel:
    """A bundle's model, its arrays checked for absurd values first (check 1) and built without overflow;
    BundleError with the reason otherwise."""
    bounded = check_magnitudes(arrays)
    if not bounded.passed:
        raise BundleError(bounded.reason)
    try:
        with _errstate():
            return LearnedModel(meta, arrays, digest)
    except (FloatingPointError, np.linalg.LinAlgError) as exc:
        raise BundleError(f"the model's arrays overflow: {exc}") from None


def same_basis(candidate: LearnedModel, current: LearnedModel | None) -> bool:
    """Whether the candidate only changes the current model's coefficients (a, the g residual): the same
    layout, spans, feature network and normalization, array for array."""
    if (
        current is None
        or candidate.meta.get("layout") != current.meta.get("layout")
        or not np.array_equal(candidate.xi, current.xi)
    ):
        return False
    names = {k for k in (*candidate.arrays, *current.arrays) if k.startswith(("phi.", "norm."))}
    return all(
        k in candidate.arrays and k in current.arrays and np.array_equal(candidate.arrays[k], current.arrays[k])
        for k in names
    )


def offline_verdict(
    candidate: LearnedModel,
    current: LearnedModel | None,
    envelope: Envelope,
    margin: float = DEFAULT_MARGIN,
    flight_judged: bool = False,
) -> Check:
    """Checks 2-5 of the module docstring, in order (check 1 is :func:`candidate_model`'s); the first that
    fails is the reason.

    ``flight_judged``: the candidate will be judged on the vehicle's recent flight as well (armed, with
    enough samples). A candidate that changes only coefficients (:func:`same_basis`: an online adaptation)
    is then not held to the validation set (check 5): that set is the aircraft as it was when the model was
    trained, the recent flight is the aircraft as it is, and adapting to the difference is the point. A new
    basis (a retrain) is held to both."""
    metrics: dict = {}
    skip_validation = flight_judged and same_basis(candidate, current)
    if skip_validation:
        metrics["validation"] = {"skipped": "coefficients only: judged on the recent flight"}
    for check in (
        lambda: check_coverage(candidate, current),
        lambda: check_drift(candidate, envelope),
        lambda: Check() if skip_validation else check_validation(candidate, current, margin, envelope.airframe),
    ):
        result = check()
        metrics.update(result.metrics or {})
        if not result.passed:
            return Check(result.reason, metrics)
    return Check(metrics=metrics)


def validation_arrays(held: list[dict], per_span: int = VALIDATION_PER_SPAN) -> dict[str, np.ndarray]:
    """A bundle's validation set from held-out samples per span (dicts with x, y, xi): at most ``per_span``
    samples of each, spread evenly in time, stored as float32."""
    xs, ys, xis, us, usf = [], [], [], [], []
    with_u = all("u" in d for d in held)
    with_sf = with_u and all("u_sf" in d for d in held)
    for d in held:
        n = len(d["x"])
        idx = np.round(np.linspace(0, n - 1, min(n, per_span))).astype(int) if n else np.zeros(0, dtype=int)
        xs.append(np.asarray(d["x"])[idx])
        ys.append(np.asarray(d["y"])[idx])
        xis.append(np.full(len(idx), float(d["xi"])))
        if with_u:
            us.append(np.asarray(d["u"])[idx])
        if with_sf:
            usf.append(np.asarray(d["u_sf"])[idx])
    out = {
        "validation.x": np.concatenate(xs).astype(np.float32),
        "validation.y": np.concatenate(ys).astype(np.float32),
        "validation.xi": np.concatenate(xis).astype(np.float32),
    }
    if with_u:
        out["validation.u"] = np.concatenate(us).astype(np.float32)
    if with_sf:
        out["validation.u_sf"] = np.concatenate(usf).astype(np.float32)
    return out


def carried_validation(arrays: dict) -> dict[str, np.ndarray]:
    """The validation arrays of a bundle's arrays, to copy into a bundle made from it."""
    return {k: arrays[k] for k in VALIDATION_KEYS + VALIDATION_INPUT_KEYS if k in arrays}
