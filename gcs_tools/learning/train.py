"""``morph-gcs train`` and ``evaluate``: DAIML on a recorded dataset, a bundle, and a report."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from autopilot.learning.bundle import save_bundle
from autopilot.learning.daiml import DaimlConfig, export_arrays, train_daiml
from autopilot.learning.dataset import dataset_hash, load_dataset
from autopilot.learning.evaluate import samples_needed, score, split_in_time
from autopilot.learning.model import LearnedModel

COMPONENTS = ("V", "alpha", "theta", "q", "h")
HELD_OUT_FRACTION = 0.25      # the last quarter of every flight: never trained on


def train(data_dir: Path, out: Path, config: DaimlConfig, key: bytes | None = None,
          report_dir: Path | None = None, log=print, compare: bool = False,
          test_dir: Path | None = None) -> dict:
    datasets = load_dataset(data_dir)
    train_parts, held = [], []
    for d in datasets:
        early, late = split_in_time(d, 1.0 - HELD_OUT_FRACTION)
        train_parts.append(early)
        held.append(late)
    spans = ", ".join(f"{d['xi']:g}" for d in datasets)
    log(f"training on {sum(len(d['t']) for d in train_parts)} samples at spans {spans}; "
        f"{config.iterations} iterations, {config.threads} torch thread(s)")
    last = [0.0]

    def progress(it, total, mse, ce):
        if it == 0 or time.monotonic() - last[0] > 2.0 or it == total - 1:
            last[0] = time.monotonic()
            bar = "#" * int(20 * (it + 1) / total)
            log(f"  [{bar:<20}] {it + 1}/{total}  mse {mse:.4g}  discriminator CE {ce:.3f}")

    result = train_daiml(train_parts, config, progress=progress)
    meta, arrays = export_arrays(result)
    model = LearnedModel(meta, arrays)
    report = {"held_out": score(model, held), "training_seconds": result.seconds,
              "samples_needed_span_0.2": samples_needed(model, held[min(1, len(held) - 1)]),
              "data_sha256": dataset_hash(data_dir), "classifier_xi_error": _xi_error(model, held)}
    meta.update({"version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "data_sha256": report["data_sha256"],
                 "metrics": {k: v for k, v in report.items() if k != "samples_needed_span_0.2"}})
    digest = save_bundle(out, meta, arrays, key)
    report["bundle"] = {"path": str(out), "sha256": digest}
    if test_dir is not None:
        unseen = load_dataset(test_dir)
        report["unseen_spans"] = score(model, unseen)
        log(f"scored spans training never saw: {', '.join(report['unseen_spans']['spans'])}")
    if compare:
        report["comparisons"] = _compare(train_parts, held, result.norm, config, log)
    if report_dir is not None:
        write_report(report, report_dir)
        plot_fit(model, held, report_dir / "fit.png")
    return report


def _compare(train_parts, held, norm, config: DaimlConfig, log) -> dict:
    """The same data and scored windows for: no discriminator, a plain f(x), a network given xi."""
    from autopilot.learning.baselines import score_predictor, train_regressor
    from autopilot.learning.evaluate import ADAPT_FRACTION
    log("comparison 1/3: DAIML with alpha = 0 (no discriminator)")
    no_disc = train_daiml(train_parts, DaimlConfig(**{**config.__dict__, "classifier_iterations": 0}), alpha=0.0)
    out = {"alpha_0": score(LearnedModel(*export_arrays(no_disc)), held)["spans"]}
    log("comparison 2/3: one network f(x) for every span")
    out["plain_f_of_x"] = score_predictor(train_regressor(train_parts, norm, False, config), held, ADAPT_FRACTION)
    log("comparison 3/3: a network f(x, xi)")
    out["xi_input"] = score_predictor(train_regressor(train_parts, norm, True, config), held, ADAPT_FRACTION)
    return out


def _xi_error(model: LearnedModel, held: list[dict]) -> dict:
    """Mean |xi_hat - xi| per span, the classifier fed [Phi(x) a_k; x] as in the controller."""
    out = {}
    for k, d in enumerate(held):
        idx = np.linspace(0, len(d["t"]) - 1, min(300, len(d["t"]))).astype(int)
        est = [model.xi_estimate(model.f(d["x"][i], model.a[k]), d["x"][i]) for i in idx]
        out[f"{d['xi']:g}"] = float(np.mean(np.abs(np.array(est) - d["xi"])))
    return out


def report_markdown(report: dict) -> str:
    lines = ["| span xi | " + " | ".join(f"nRMSE {c}" for c in COMPONENTS) + " | scored samples |",
             "| --- |" + " --- |" * (len(COMPONENTS) + 1)]
    for xi, s in report["held_out"]["spans"].items():
        lines.append(f"| {xi} | " + " | ".join(f"{v:.3f}" for v in s["nrmse"]) + f" | {s['samples']} |")
    lines += ["", "Adaptation: " + report["held_out"]["adaptation"] + "; held out: the last quarter of every flight.",
              "", "| adaptation samples | mean nRMSE |", "| --- | --- |"]
    lines += [f"| {r['adapt_samples']} | {r['nrmse_mean']:.3f} |" for r in report.get("samples_needed_span_0.2", [])]
    lines += ["", "classifier mean |xi_hat - xi|: " + ", ".join(
        f"{k}: {v:.3f}" for k, v in report.get("classifier_xi_error", {}).items())]
    if "unseen_spans" in report:
        lines += ["", "Spans training never saw:", "", "| span xi | " + " | ".join(COMPONENTS) + " |",
                  "| --- |" + " --- |" * len(COMPONENTS)]
        lines += [f"| {xi} | " + " | ".join(f"{v:.3f}" for v in s["nrmse"]) + " |"
                  for xi, s in report["unseen_spans"]["spans"].items()]
    if "comparisons" in report:
        lines += ["", "Mean nRMSE over the five components, same scored windows:", "",
                  "| span xi | DAIML | alpha = 0 | plain f(x) | f(x, xi) |", "| --- | --- | --- | --- | --- |"]
        c = report["comparisons"]
        for xi, s in report["held_out"]["spans"].items():
            row = [np.mean(s["nrmse"])] + [np.mean(c[k][xi]["nrmse"]) for k in ("alpha_0", "plain_f_of_x", "xi_input")]
            lines.append(f"| {xi} | " + " | ".join(f"{v:.3f}" for v in row) + " |")
    return "\n".join(lines) + "\n"


def plot_fit(model: LearnedModel, held: list[dict], path: Path) -> Path:
    """Measured y against the adapted prediction, per component and span (like the paper's Fig. 3)."""
    from autopilot.learning.evaluate import adapt_a
    from ..plots import plt
    fig, axes = plt.subplots(len(COMPONENTS), len(held), figsize=(3 * len(held), 9), squeeze=False)
    for j, d in enumerate(held):
        early, late = split_in_time(d, 0.2)
        a = adapt_a(model, early["x"], early["y"])
        pred = model.f(late["x"], a)
        for i, c in enumerate(COMPONENTS):
            ax = axes[i][j]
            ax.plot(late["t"], late["y"][:, i], lw=0.8, label="measured y")
            ax.plot(late["t"], pred[:, i], lw=0.8, label="Phi(x) a")
            if j == 0:
                ax.set_ylabel(f"f_{i + 1} ({c})", fontsize=8)
            if i == 0:
                ax.set_title(f"xi = {d['xi']:g}", fontsize=9)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(report: dict, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "report.json").write_text(json.dumps(report, indent=2))
    (directory / "report.md").write_text(report_markdown(report))
