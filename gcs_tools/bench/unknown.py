"""The unknown aircraft: a family of plants that differ from the autopilot's file, each learned from its flights.

For every variant of a small seeded family (:mod:`morph_core.perturb`):

1. the plant's own trim at the paper's target (40 m/s, 5000 m, xi 0.2); none: the row says "no trim";
2. a short data campaign on that plant through MAVLink (``morph-gcs collect --plant-airframe``), the
   autopilot on its nominal file (y = xdot - g(x) u with the file's g);
3. DAIML on it (``morph-gcs train``'s code, fewer iterations than the shipped model's, no classifier
   and no reference network: nothing here flies them);
4. the paper scenario with every row of :data:`ROWS`, J against the plant's true trim (the aircraft's
   real equilibrium at the target: a controller that ends at the nominal file's trim pays for it).

Then per controller the median and the worst over the family, and the goals.
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from autopilot import DEFAULT_AIRFRAME as AUTOPILOT_AIRFRAME
from autopilot import data_path as autopilot_data
from autopilot.learning.daiml import DaimlConfig
from autopilot.learning.defaults import default_bundle_path
from morph_core.airframe import load_airframe
from morph_core.errors import MorphError, TrimError
from morph_core.perturb import CASES, airframe_toml, perturb
from morph_core.trim import trim_level

from ..learning.collect import DEFAULT_SPANS, collect
from ..learning.train import train
from . import paper
from .unknown_defaults import FAMILY, ITERATIONS, MINUTES_PER_SPAN, POLISH

GOAL_SAVING_PCT = 45.0
GOAL_FLOOR_RATIO = 2.0  # held-out adapted nRMSE at most this times the true-g floor, every learned row
GOAL_V_M_S, GOAL_H_M = 0.05, 0.1
BASELINE = "lqr_fixed_span"
COORDINATED = "csdre_manifold"
# row: (controller, parameters, model): "learned" the model trained on this plant, "shipped" the
# nominal one, "-" none used (the nominal airframe's LQRs)
ROWS = {
    "lqr_fixed_span": ("lqr_fixed_span", (), "-"),
    "lqr_span_input": ("lqr_span_input", (), "-"),
    "lqr_learned": ("lqr_learned", (), "learned"),
    "csdre_manifold": ("csdre_manifold", (), "learned"),
    "csdre_paper": ("csdre_paper", (), "learned"),
    "adp": ("adp", (), "learned"),
    "csdre_manifold_airframe_trim": ("csdre_manifold", ("TRIM_SRC=0",), "learned"),
    "csdre_manifold_shipped_model": ("csdre_manifold", (), "shipped"),
}


def variant_of(spec: str, base):
    """'more-drag' (a named case) or 'seed:N' (a seeded draw) -> Variant."""
    if spec.startswith("seed:"):
        try:
            seed = int(spec[5:])
        except ValueError:
            raise MorphError(f"variant {spec!r}: seed:N needs an integer N") from None
        return perturb(base, seed=seed)
    if spec not in CASES:
        raise MorphError(f"unknown variant {spec!r}; give seed:N or one of {', '.join(CASES)}")
    return perturb(base, case=spec)


def check_family(specs) -> list[str]:
    base = load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))
    for s in specs:
        variant_of(s, base)
    if len(set(specs)) != len(specs):
        raise MorphError(f"the family names a variant twice: {', '.join(specs)}")
    return list(specs)


def _fly(row: str, plant_file: Path, model: Path, through: str, truth_trim) -> dict:
    controller, params, _ = ROWS[row]
    fly = paper.fly_mavlink if through == "mavlink" else paper.fly_inprocess
    try:
        r = fly(row, "none", setup=(controller, params), plant_airframe=plant_file, model=model)
    except TrimError as exc:  # in process: the learned model has no trim at the target
        return {"no_trim": str(exc)}
    except MorphError as exc:  # through MAVLink: the vehicle refused the target (arming)
        return {"no_trim": str(exc)} if "trim" in str(exc) else {"failed": str(exc)}
    s = r["stats"] or {}
    return {
        **paper.cost(r["columns"], truth_trim),
        "fallbacks": int(s.get("fallbacks", 0)),
        "controller_trim": r["trim"].as_dict() if hasattr(r["trim"], "as_dict") else None,
        "_columns": r["columns"],
    }


def learn_model(
    plant_file: Path,
    airframe,
    workdir: Path,
    seed: int,
    minutes_per_span: float = MINUTES_PER_SPAN,
    iterations: int = ITERATIONS,
    polish: int = POLISH,
) -> tuple[Path, dict]:
    """Steps 2 and 3 for the plant flying ``plant_file`` (``airframe``: that file loaded, the truth the
    training report scores against): the bundle ``workdir/model.morph`` and what it took. The campaign
    learns its variant models with this too. A failed data campaign raises MorphError, OSError or
    RuntimeError."""
    t0 = time.monotonic()
    meta = collect(
        workdir / "data", DEFAULT_SPANS, minutes_per_span, seed=seed, log=lambda s: None, plant_airframe=plant_file
    )
    out = {"collect_wall_s": time.monotonic() - t0, "samples": sum(e["samples"] for e in meta["spans"].values())}
    t0 = time.monotonic()
    bundle = workdir / "model.morph"
    cfg = DaimlConfig(iterations=iterations, polish_iterations=polish, classifier_iterations=0)
    report = train(workdir / "data", bundle, cfg, log=lambda s: None, reference=False, airframe=airframe)
    out["train_wall_s"] = time.monotonic() - t0
    held = report["held_out"]["summary"]
    out["model"] = {
        "held_out_nrmse": {
            "adapted": held["adapted"],
            "no_adaptation": held["no_adaptation"],
            "floor": held.get("floor"),
            "per_row": held.get("per_row"),
        },
        "span_effect": report["span_effect"],
        "g_residual": report.get("g_residual"),
        "coverage": report.get("coverage"),
    }
    return bundle, out


def run_variant(
    spec: str,
    workdir: Path,
    index: int,
    rows=tuple(ROWS),
    through: str = "inprocess",
    minutes_per_span: float = MINUTES_PER_SPAN,
    iterations: int = ITERATIONS,
    polish: int = POLISH,
    log=lambda line: None,
) -> dict:
    base = load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))
    variant = variant_of(spec, base)
    out = {"variant": spec, **variant.as_dict()}
    plant_file = workdir / "airframe.toml"
    plant_file.write_text(airframe_toml(variant))
    try:
        truth = trim_level(variant.airframe, paper.TARGET.airspeed_m_s, paper.TARGET.alt_m, paper.XI_E)
    except TrimError as exc:
        log(f"  {spec}: no trim ({exc})")
        return {**out, "no_trim": str(exc)}
    out["trim"] = truth.as_dict()
    try:
        bundle, learned = learn_model(
            plant_file, variant.airframe, workdir, index, minutes_per_span, iterations, polish
        )
    except (MorphError, OSError, RuntimeError) as exc:
        log(f"  {spec}: campaign failed ({exc})")
        return {**out, "failed": f"campaign: {exc}"}
    out.update(learned)
    held = learned["model"]["held_out_nrmse"]
    log(
        f"  {spec}: {out['samples']} samples in {out['collect_wall_s']:.0f} s, trained in "
        f"{out['train_wall_s']:.0f} s (held-out nRMSE mean {held['adapted']['mean']:.3f})"
    )
    models = {"learned": bundle, "shipped": default_bundle_path(), "-": default_bundle_path()}
    out["controllers"] = {}
    for row in rows:
        out["controllers"][row] = _fly(row, plant_file, models[ROWS[row][2]], through, truth)
        c = out["controllers"][row]
        log(f"    {row}: " + (f"J {c['cost']:.0f}" if "cost" in c else f"{c}"))
    base_j = out["controllers"].get(BASELINE, {}).get("cost")
    for c in out["controllers"].values():
        if "cost" in c and base_j:
            c["saving_pct"] = 100.0 * (1.0 - c["cost"] / base_j)
    return out


def _summary(variants: list[dict], rows) -> dict:
    out: dict[str, dict] = {}
    for row in rows:
        flown = [v["controllers"][row] for v in variants if "controllers" in v and "cost" in v["controllers"][row]]
        refused = sum(1 for v in variants if "controllers" in v and "no_trim" in v["controllers"][row])
        if not flown:
            out[row] = {"flown": 0, "no_trim": refused}
            continue
        J = [c["cost"] for c in flown]
        sav = [c["saving_pct"] for c in flown if "saving_pct" in c]
        ev = [abs(c["final_error"]["airspeed_m_s"]) for c in flown]
        eh = [abs(c["final_error"]["alt_m"]) for c in flown]
        out[row] = {
            "flown": len(flown),
            "no_trim": refused,
            "cost": {"median": statistics.median(J), "worst": max(J)},
            "saving_pct": {"median": statistics.median(sav), "worst": min(sav)} if sav else None,
            "final_error_abs": {
                "airspeed_m_s": {"median": statistics.median(ev), "worst": max(ev)},
                "alt_m": {"median": statistics.median(eh), "worst": max(eh)},
            },
            "fallbacks": sum(c["fallbacks"] for c in flown),
        }
    return out


def _worst_ratio(rows) -> float | None:
    """The largest ratio to the floor over the rows; None if a row has none (its floor is zero)."""
    ratios = [r["ratio"] for r in rows]
    return None if any(r is None for r in ratios) else max(ratios)


def goals(variants: list[dict], summary: dict) -> dict:
    learned = [v for v in variants if "controllers" in v]
    game = [v["controllers"].get(COORDINATED, {}) for v in learned]
    every = bool(game) and all(
        "cost" in c
        and c.get("saving_pct", -1e9) >= GOAL_SAVING_PCT
        and abs(c["final_error"]["airspeed_m_s"]) <= GOAL_V_M_S
        and abs(c["final_error"]["alt_m"]) <= GOAL_H_M
        for c in game
    )
    s_game, s_lqrs = summary.get(COORDINATED, {}), summary.get("lqr_span_input", {})
    beats = "cost" in s_game and "cost" in s_lqrs and s_game["cost"]["median"] < s_lqrs["cost"]["median"]
    ratios = {  # None: a row over a zero floor, which no error is within a multiple of
        v["variant"]: _worst_ratio(v["model"]["held_out_nrmse"]["per_row"].values())
        for v in learned
        if (v.get("model") or {}).get("held_out_nrmse", {}).get("per_row")
    }
    known = [r for r in ratios.values() if r is not None]
    return {
        "held_out_within_floor": {
            "met": bool(ratios)
            and len(ratios) == len(learned)
            and len(known) == len(ratios)
            and max(known) <= GOAL_FLOOR_RATIO,
            "goal": f"adapted held-out nRMSE <= {GOAL_FLOOR_RATIO:g} x the true-g floor on "
            "every learned row (max over spans)",
            "worst_ratio": ratios,
        },
        "csdre_manifold_every_variant": {
            "met": every,
            "goal": f">= {GOAL_SAVING_PCT:g} % saving, within {GOAL_V_M_S} m/s and {GOAL_H_M} m",
        },
        "csdre_manifold_beats_lqr_span_input_median": {
            "met": beats,
            "values": [s_game.get("cost", {}).get("median"), s_lqrs.get("cost", {}).get("median")],
        },
    }


def run(
    family=FAMILY,
    rows=tuple(ROWS),
    through: str = "inprocess",
    minutes_per_span: float = MINUTES_PER_SPAN,
    iterations: int = ITERATIONS,
    polish: int = POLISH,
    plots: Path | None = None,
    log=lambda line: None,
) -> dict:
    if through not in ("mavlink", "inprocess"):
        raise MorphError(f"through must be mavlink or inprocess, got {through!r}")
    family = check_family(family)
    variants = []
    t_all = time.monotonic()
    for k, spec in enumerate(family):
        log(f"unknown aircraft: {spec} ({k + 1}/{len(family)})")
        with tempfile.TemporaryDirectory(prefix="morph-unknown-") as tmp:
            v = run_variant(spec, Path(tmp), k, rows, through, minutes_per_span, iterations, polish, log)
        flights = {row: c.pop("_columns") for row, c in v.get("controllers", {}).items() if "_columns" in c}
        if plots is not None and flights:
            from ..plots import plot_comparison, trim_targets

            tp = trim_level(
                variant_of(spec, load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))).airframe,
                paper.TARGET.airspeed_m_s,
                paper.TARGET.alt_m,
                paper.XI_E,
            )
            name = spec.replace(":", "_")
            v["plots"] = [
                str(p)
                for p in plot_comparison(
                    flights, Path(plots) / "unknown" / name, f"unknown aircraft {spec}", trim_targets(tp, paper.XI_E)
                )
            ]
        variants.append(v)
    summary = _summary(variants, rows)
    return {
        "benchmark": "unknown",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "through": through,
        "family": list(family),
        "minutes_per_span": minutes_per_span,
        "spans": list(DEFAULT_SPANS),
        "iterations": iterations,
        "polish_iterations": polish,
        "target": [paper.TARGET.airspeed_m_s, paper.TARGET.alt_m],
        "xi_e": paper.XI_E,
        "rows": {r: {"controller": ROWS[r][0], "parameters": list(ROWS[r][1]), "model": ROWS[r][2]} for r in rows},
        "variants": variants,
        "summary": summary,
        "goals": goals(variants, summary),
        "wall_s": time.monotonic() - t_all,
    }


def _cell_error(c: dict) -> str:
    return f"{c['final_error']['airspeed_m_s']:+.3f} m/s | {c['final_error']['alt_m']:+.2f} m"


def markdown(r: dict) -> str:
    lines = [
        f"Unknown aircraft (flights {r['through']}), {r['date']}, {r['machine']['cpus']} CPUs: per variant a "
        f"{r['minutes_per_span']:g} min x {len(r['spans'])} span campaign through MAVLink, DAIML "
        f"{r['iterations']} iterations + {r['polish_iterations']} L-BFGS steps; J over 60 s against the "
        f"plant's own trim; {r['wall_s']:.0f} s wall",
        "",
        "| variant | controller | J | saving vs lqr_fixed_span | settle (0.5 m/s, 1 m) | final V error "
        "| final h error | fallbacks |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for v in r["variants"]:
        if "no_trim" in v:
            lines.append(f"| {v['variant']} | every | no trim: {v['no_trim']} | | | | | |")
            continue
        if "failed" in v:
            lines.append(f"| {v['variant']} | every | failed: {v['failed']} | | | | | |")
            continue
        for row, c in v["controllers"].items():
            if "no_trim" in c or "failed" in c:
                what = "no trim (learned model)" if "no_trim" in c else f"failed: {c['failed']}"
                lines.append(f"| {v['variant']} | {row} | {what} | | | | | |")
                continue
            sav = c.get("saving_pct")
            settle = "never" if c["settle_time_s"] is None else f"{c['settle_time_s']:.1f} s"
            lines.append(
                f"| {v['variant']} | {row} | {c['cost']:.0f} | {'-' if row == BASELINE else f'{sav:.1f} %'} "
                f"| {settle} | {_cell_error(c)} | {c['fallbacks']} |"
            )
    lines += [
        "",
        "Over the family (median / worst; errors as absolute values):",
        "",
        "| controller | J | saving vs lqr_fixed_span | final V error | final h error | fallbacks | no trim |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row, s in r["summary"].items():
        if not s["flown"]:
            lines.append(f"| {row} | - | - | - | - | - | {s['no_trim']} |")
            continue
        sav = s["saving_pct"]
        e = s["final_error_abs"]
        lines.append(
            f"| {row} | {s['cost']['median']:.0f} / {s['cost']['worst']:.0f} | "
            + ("-" if row == BASELINE or sav is None else f"{sav['median']:.1f} / {sav['worst']:.1f} %")
            + f" | {e['airspeed_m_s']['median']:.3f} / {e['airspeed_m_s']['worst']:.3f} m/s "
            f"| {e['alt_m']['median']:.2f} / {e['alt_m']['worst']:.2f} m | {s['fallbacks']} | {s['no_trim']} |"
        )
    lines += [
        "",
        "| variant | samples | campaign (s wall) | training (s wall) | held-out nRMSE mean / worst "
        "(V', alpha', q', adapted) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for v in r["variants"]:
        if "model" in v:
            m = v["model"]["held_out_nrmse"]["adapted"]
            lines.append(
                f"| {v['variant']} | {v['samples']} | {v['collect_wall_s']:.0f} | {v['train_wall_s']:.0f} "
                f"| {m['mean']:.4f} / {m['max']:.4f} |"
            )
    lines += [
        "",
        "Held out against the true-g floor (the plant's own file scored on the same samples), max over spans, adapted:",
        "",
        "| variant | row | model nRMSE | floor nRMSE | ratio |",
        "| --- | --- | --- | --- | --- |",
    ]
    for v in r["variants"]:
        for row, e in ((v.get("model") or {}).get("held_out_nrmse", {}).get("per_row") or {}).items():
            lines.append(
                f"| {v['variant']} | {row}' | {e['adapted_max']:.4f} | {e['floor_max']:.4f} | "
                + (f"{e['ratio']:.2f} |" if e["ratio"] is not None else "none (zero floor) |")
            )
    g = r["goals"]
    if "held_out_within_floor" in g:
        lines += [
            "",
            f"Goal: {g['held_out_within_floor']['goal']}: {'met' if g['held_out_within_floor']['met'] else 'not met'}.",
        ]
    lines += [
        "",
        f"Goals: csdre_manifold {g['csdre_manifold_every_variant']['goal']} on every variant: "
        f"{'met' if g['csdre_manifold_every_variant']['met'] else 'not met'}; beats lqr_span_input (nominal "
        f"airframe) in median J: {'met' if g['csdre_manifold_beats_lqr_span_input_median']['met'] else 'not met'}.",
    ]
    return "\n".join(lines) + "\n"
