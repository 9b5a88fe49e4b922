"""``morph-gcs train`` and ``evaluate``: DAIML on a recorded dataset, a bundle, and a report."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.learning.acceptance import VALIDATION_PER_SPAN, as_flown_error, validation_arrays, validation_set
from autopilot.learning.bundle import save_bundle
from autopilot.learning.coverage import Coverage
from autopilot.learning.daiml import DaimlConfig, export_arrays, train_daiml
from autopilot.learning.dataset import dataset_hash, load_dataset, measurement_notice, row_inputs
from autopilot.learning.evaluate import (
    ADAPT_FRACTION,
    HOLD_OUT_BLOCK_S,
    HOLD_OUT_EVERY,
    adapt,
    hold_out,
    score,
    split_in_time,
)
from autopilot.learning.model import G_TERMS, LearnedModel
from morph_core.airframe import Airframe, load_airframe
from morph_core.longitudinal import derivatives
from morph_core.trim import linearize

COMPONENTS = ("V", "alpha", "theta", "q", "h")
DYNAMIC = (0, 1, 3)
PAPER_TRIM = (40.0, 5000.0, 0.2)  # V m/s, h m, xi: where the span effect B_xi is compared


def airframe_truth(airframe: Airframe):
    """truth(x (M, 5), inputs per row (M, 5, 2), xi scalar or (M,)) -> x' of the airframe file's equations
    (M, 5): the floor's reference (with the plant's own file, the true-g floor)."""

    def truth(x, U, xi):
        x = np.asarray(x, dtype=float).reshape(-1, 5)
        xi = np.broadcast_to(np.asarray(xi, dtype=float), (len(x),))
        out = np.empty((len(x), 5))
        for rows, u in (((0, 1), U[:, 0, :]), ((2, 3, 4), U[:, 2, :])):  # each row with the inputs it was formed with
            d = derivatives(airframe, tuple(x.T), u[:, 0], u[:, 1], xi, lib=np)
            for i in rows:
                out[:, i] = d[i]
        return out

    return truth


def span_effect(model: LearnedModel, airframe: Airframe, target=PAPER_TRIM) -> dict:
    """The learned d x_n'/d xi at the airframe's trim against the airframe's own B_xi."""
    lin = linearize(airframe, *target)
    learned = model.drift_span_derivative(np.array(lin.trim.state), target[2])
    truth = lin.B_xi[:, 0]
    rel = [float((l - t) / t) if abs(t) > 1e-9 else None for l, t in zip(learned, truth)]
    return {
        "trim": {"airspeed_m_s": target[0], "alt_m": target[1], "xi": target[2]},
        "learned": [float(v) for v in learned],
        "airframe": [float(v) for v in truth],
        "relative_error": rel,
    }


def train(
    data_dir: Path,
    out: Path,
    config: DaimlConfig,
    key: bytes | None = None,
    report_dir: Path | None = None,
    log=print,
    compare: bool = False,
    test_dir: Path | None = None,
    reference: bool = True,
    airframe: Airframe | None = None,
) -> dict:
    """DAIML on the dataset ``data_dir`` into the bundle ``out``; the report (held-out scores, coverage, ...).

    ``airframe``: the plant's true airframe when the benchmark knows it (the floor is then the true-g
    floor); default the autopilot's file, which is also the g that made y and that the g residual corrects.
    """
    design = load_airframe(data_path(DEFAULT_AIRFRAME))
    airframe = airframe or design
    truth = airframe_truth(airframe)
    datasets = load_dataset(data_dir)
    notice = measurement_notice(datasets)
    if notice:
        log(f"note: {notice}")
    train_parts, held = [], []
    for d in datasets:
        trained, out_ = hold_out(d)
        train_parts.append(trained)
        held.append(out_)
    spans = ", ".join(f"{d['xi']:g}" for d in datasets)
    log(
        f"training on {sum(len(d['t']) for d in train_parts)} samples at spans {spans}; rows "
        f"{', '.join(COMPONENTS[i] for i in config.rows)} learned with p = {config.features}; "
        f"{config.iterations} iterations, {config.threads} torch thread(s)"
    )
    last = [0.0]

    def progress(it, total, mse, ce):
        if it == 0 or time.monotonic() - last[0] > 2.0 or it == total - 1:
            last[0] = time.monotonic()
            bar = "#" * int(20 * (it + 1) / total)
            log(f"  [{bar:<20}] {it + 1}/{total}  mse {mse:.4g}  discriminator CE {ce:.3f}")

    result = train_daiml(train_parts, config, progress=progress, airframe=design)
    meta, arrays = export_arrays(result)
    ref_seconds = None
    if reference:
        from autopilot.learning.baselines import train_regressor

        log("reference: a network f(x, xi) on the same samples (shipped in the bundle for scoring only)")
        t0 = time.monotonic()
        _, ref_arrays = train_regressor(train_parts, result.norm.x_mean, result.norm.x_std, True, config)
        ref_seconds = time.monotonic() - t0
        arrays.update(ref_arrays)
    # The held-out samples travel with the model: a vehicle scores every later candidate on them.
    arrays.update(validation_arrays(held))
    meta["validation"] = {
        "samples_per_span": VALIDATION_PER_SPAN,
        "source": f"the held-out blocks (every "
        f"{HOLD_OUT_EVERY}th {HOLD_OUT_BLOCK_S:g} s of every flight), spread evenly",
        "samples": int(len(arrays["validation.xi"])),
    }
    # where the model has data: the vehicle refuses targets far from it
    meta["coverage"], cov_arrays = Coverage.from_datasets(train_parts).to_bundle()
    arrays.update(cov_arrays)
    model = LearnedModel(meta, arrays)
    val = validation_set(model)
    assert val is not None  # the validation arrays were put in just above
    meta["validation"]["error"] = as_flown_error(
        model,
        val["x"],
        val["xi"],
        val["y"],
        model,  # the anchor
        row_inputs(val) if "u" in val else None,
        design,
    )
    report = {
        "layout": meta["layout"],
        "training_seconds": result.seconds,
        "phase_seconds": result.phase_seconds,
        "reference_seconds": ref_seconds,
        "data_sha256": dataset_hash(data_dir),
        "measurement": {f"{d['xi']:g}": d["measurement"] for d in datasets},
        "held_out": score(model, held, truth=truth, airframe=design),
        "span_effect": span_effect(model, airframe),
        "line_residual": model.line_residual,
        "g_residual": dict(zip(G_TERMS, map(float, model.g_residual))),
        "coverage": model.coverage.summary() if model.coverage is not None else None,
    }
    if test_dir is not None:
        unseen = load_dataset(test_dir)
        report["unseen_spans"] = score(model, unseen, truth=truth, airframe=design)
        log(f"scored spans training never saw: {', '.join(report['unseen_spans']['spans'])}")
    meta.update(
        {
            "version": 1,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "data_sha256": report["data_sha256"],
            "metrics": _metrics(report),
        }
    )
    digest = save_bundle(out, meta, arrays, key)
    report["bundle"] = {"path": str(out), "sha256": digest}
    if compare:
        report["comparisons"] = _compare(train_parts, held, result.norm, config, log)
    if report_dir is not None:
        write_report(report, report_dir)
        plot_fit(model, held, report_dir / "fit.png", design)
    return report


def _metrics(report: dict) -> dict:
    """What the bundle carries about itself: the compact summaries, not the whole report."""
    out = {
        "held_out": {
            "summary": report["held_out"]["summary"],
            "nrmse": {xi: s["nrmse"] for xi, s in report["held_out"]["spans"].items()},
        },
        "span_effect": report["span_effect"],
        "training_seconds": report["training_seconds"],
    }
    if "unseen_spans" in report:
        out["unseen_spans"] = {
            "summary": report["unseen_spans"]["summary"],
            "nrmse": {xi: s["nrmse"] for xi, s in report["unseen_spans"]["spans"].items()},
        }
    return out


def _compare(train_parts, held, norm, config: DaimlConfig, log) -> dict:
    """The same data and scored windows for: the paper preset, no discriminator, a plain f(x)."""
    from autopilot.learning.baselines import score_predictor, train_regressor

    out = {}
    alternatives: list[tuple[str, DaimlConfig, float | None]] = [
        (
            "paper_preset",
            DaimlConfig.preset("paper", iterations=config.iterations, seed=config.seed, classifier_iterations=0),
            None,
        )
    ]
    if config.alpha > 0:
        alternatives.append(("alpha_0", DaimlConfig(**{**config.__dict__, "classifier_iterations": 0}), 0.0))
    else:
        alternatives.append(("alpha_0.1", DaimlConfig(**{**config.__dict__, "classifier_iterations": 0}), 0.1))
    for i, (name, cfg, alpha) in enumerate(alternatives):
        log(f"comparison {i + 1}/{len(alternatives) + 1}: {name}")
        res = train_daiml(train_parts, cfg, alpha=alpha)
        out[name] = score(LearnedModel(*export_arrays(res)), held, airframe=load_airframe(data_path(DEFAULT_AIRFRAME)))[
            "spans"
        ]
    log(f"comparison {len(alternatives) + 1}/{len(alternatives) + 1}: one network f(x) for every span")
    predict, _ = train_regressor(train_parts, norm.x_mean, norm.x_std, False, config)
    out["plain_f_of_x"] = score_predictor(predict, held, ADAPT_FRACTION)
    return out


def _row(values, rows=DYNAMIC) -> str:
    return " / ".join(f"{values[i]:.4f}" for i in rows)


def _cases_table(result: dict) -> list[str]:
    """Mean and worst nRMSE over spans and the rows V', alpha', q' for every case."""
    s = result["summary"]
    lines = [
        "| case | mean nRMSE (V', alpha', q') | worst |",
        "| --- | --- | --- |",
        f"| no adaptation (a at the true span) | {s['no_adaptation']['mean']:.4f} | {s['no_adaptation']['max']:.4f} |",
    ]
    lines += [
        f"| adapted on {r['adapt_samples']} samples | {r['mean']:.4f} | {r['max']:.4f} |" for r in s["by_samples"]
    ]
    lines.append(f"| adapted on the whole window | {s['adapted']['mean']:.4f} | {s['adapted']['max']:.4f} |")
    if "reference" in s:
        lines.append(f"| reference network f(x, xi) | {s['reference']['mean']:.4f} | {s['reference']['max']:.4f} |")
    if "floor" in s:
        lines.append(
            f"| measurement floor (y against the truth drift) | {s['floor']['mean']:.4f} | {s['floor']['max']:.4f} |"
        )
    return lines


def _span_table(result: dict) -> list[str]:
    first = next(iter(result["spans"].values()))
    kinds = [k for k in ("projection", "classifier") if k in first["span_estimate"]]
    lines = ["| span xi | " + " | ".join(f"{k} xi_hat" for k in kinds) + " |", "| --- |" + " --- |" * len(kinds)]
    for xi, s in result["spans"].items():
        lines.append(f"| {xi} | " + " | ".join(f"{s['span_estimate'][k]:.4f}" for k in kinds) + " |")
    return lines


def _span_rows(result: dict) -> list[str]:
    lines = [
        "| span xi | " + " | ".join(f"nRMSE {c}" for c in COMPONENTS) + " | no adaptation V' / alpha' / q' "
        "| floor V' / alpha' / q' | scored samples |",
        "| --- |" + " --- |" * (len(COMPONENTS) + 3),
    ]
    for xi, s in result["spans"].items():
        floor = _row(s["floor"]["nrmse"]) if s.get("floor", {}).get("nrmse") else "-"
        lines.append(
            f"| {xi} | "
            + " | ".join(f"{v:.4f}" for v in s["nrmse"])
            + f" | {_row(s['no_adaptation']['nrmse'])} | {floor} | {s['samples']} |"
        )
    return lines


def report_markdown(report: dict) -> str:
    lay = report.get("layout", {})
    rows = ", ".join(COMPONENTS[i] for i in lay.get("learned_rows", range(5)))
    lines = [
        f"Learned rows: {rows}; p = {lay.get('features')}; span map {lay.get('span_map')}. "
        f"Protocol: {report['held_out']['protocol']}; held out: every {HOLD_OUT_EVERY}th block of "
        f"{HOLD_OUT_BLOCK_S:g} s of every flight.",
        "",
        "Held out, trained spans (adapted on the whole window):",
        "",
    ]
    lines += _span_rows(report["held_out"]) + ["", "Cases, trained spans:", ""] + _cases_table(report["held_out"])
    if "unseen_spans" in report:
        lines += ["", "Spans training never saw (adapted on the whole window):", ""] + _span_rows(
            report["unseen_spans"]
        )
        lines += ["", "Cases, unseen spans:", ""] + _cases_table(report["unseen_spans"])
        lines += ["", "Span estimate from the adapted a, unseen spans:", ""] + _span_table(report["unseen_spans"])
    se = report.get("span_effect")
    if se:
        lines += [
            "",
            f"Span effect d x_n'/d xi at the trim V = {se['trim']['airspeed_m_s']:g} m/s, "
            f"h = {se['trim']['alt_m']:g} m, xi = {se['trim']['xi']:g}:",
            "",
            "| | " + " | ".join(COMPONENTS) + " |",
            "| --- |" + " --- |" * len(COMPONENTS),
            "| learned | " + " | ".join(f"{v:+.4f}" for v in se["learned"]) + " |",
            "| airframe | " + " | ".join(f"{v:+.4f}" for v in se["airframe"]) + " |",
            "| relative error | "
            + " | ".join("-" if v is None else f"{100 * v:+.1f} %" for v in se["relative_error"])
            + " |",
        ]
    if "comparisons" in report:
        c = report["comparisons"]
        names = list(c)
        lines += [
            "",
            "Mean nRMSE over V', alpha', q', same scored windows (trained spans, held out):",
            "",
            "| span xi | this model | " + " | ".join(names) + " |",
            "| --- |" + " --- |" * (len(names) + 1),
        ]
        for xi, s in report["held_out"]["spans"].items():
            vals = [np.mean([s["nrmse"][i] for i in DYNAMIC])] + [
                np.mean([c[k][xi]["nrmse"][i] for i in DYNAMIC]) for k in names
            ]
            lines.append(f"| {xi} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return "\n".join(lines) + "\n"


def plot_fit(model: LearnedModel, held: list[dict], path: Path, airframe: Airframe | None = None) -> Path:
    """Measured y against the adapted prediction, per component and span (like the paper's Fig. 3): adapted
    on each held-out flight's early window, drawn on its later one (:func:`gcs_tools.plots.plot_fit`);
    ``airframe``: the file whose g made y (for the g residual)."""
    from ..plots import plot_fit as draw

    panels = []
    for d in held:
        early, late = split_in_time(d, ADAPT_FRACTION)
        fit = adapt(model, early["x"], early["y"], row_inputs(early), airframe)
        panels.append(
            {
                "xi": d["xi"],
                "t_s": late["t"],
                "measured": late["y"],
                "predicted": fit.predict(model, late["x"], row_inputs(late), airframe),
            }
        )
    return draw(panels, path)


def write_report(report: dict, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "report.json").write_text(json.dumps(report, indent=2))
    (directory / "report.md").write_text(report_markdown(report))
