"""The paper's comparison (Section V): every controller from x_n(0) to the target, one cost J.

Scenario: the shipped ``paper`` scenario (``gcs_tools/scenarios/data/paper.toml``): x_n(0) = [35 m/s,
0.1968, 0.1729, 0, 4990 m] (the plant's default initial state), target V = 40 m/s, h = 5000 m at
xi_e = 0.2, 60 s, elevator |delta_e| <= 0.7 rad, throttle 0..100 %. Every row is flown by
:func:`gcs_tools.scenarios.fly` (the vehicle's own pipeline, in process or through the full MAVLink SITL)
and scored by the one metric extractor (:mod:`gcs_tools.scenarios.metrics`):

    J = 1/2 integral_0^60 ( ||x_n - x_e||^2_Qu + ||u_n - u_e||^2_Ru ) dt,
    Qu = diag(20, 2000, 700, 200, 2), Ru = diag(1500, 0.25),

over the plant's truth at 100 Hz (u_n: the actual actuator positions, noise included), beside
J_total = J plus the span's effort (docs/metrics.md). The autopilot's error clipping (ERR_MAX_ALT,
ERR_MAX_SPD) is off here for every controller: the paper's controllers see the true errors.

Rows (:data:`ROWS`, :data:`gcs_tools.scenarios.controllers.CONTROLLER_ROWS`): every controller with its
defaults, the ADP's zero start and airframe-model variant, and the fair baselines: the fixed-span LQR
designed with J's own weights (``lqr_fixed_span_jw``) and the cooperative SDRE on the game's model and
weights (``sdre_coop``).
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from autopilot import DEFAULT_AIRFRAME as AUTOPILOT_AIRFRAME
from autopilot import data_path as autopilot_data
from autopilot.controllers import FlightTarget, resolve
from autopilot.controllers.csdre import GAME_Q, GAME_R
from autopilot.trim_cache import TrimCache
from morph_core.airframe import load_airframe
from morph_core.errors import ControllerSpecError, TrimError
from sitl_plant import data_path as plant_data
from sitl_plant.recorder import load_truth_log
from sitl_plant.settings import load_settings

from ..scenarios.controllers import CONTROLLER_ROWS, controller_setup
from ..scenarios.metrics import METRIC_KEYS, extract

TARGET = FlightTarget(40.0, 5000.0)
XI_E = 0.2
SECONDS = 60.0
DT_S = 0.01
PAPER_SAVING_PCT = 40.26
GOAL_SAVING_PCT = 45.0
NOISE = {"none": None, "paper": "noise_paper.toml"}
BASELINE = "lqr_fixed_span"
FAIR_BASELINE = "lqr_fixed_span_jw"  # fixed span, designed with J's own weights
NO_CLIPPING = ("REF_MODE=0", "ERR_MAX_ALT=0", "ERR_MAX_SPD=0")  # the paper's: the controllers see the state
COORDINATED = "csdre_manifold"
PAPER_SAVING_VS_ADP_PCT = 25.35
# Rows of the table, (row name: controller, NAME=VALUE parameters): one list for the bench, the campaigns and
# the scenario flights. The ADP airframe variant takes its own best span weight (docs/controllers-overview.md,
# "The ADP baseline").
ROWS = CONTROLLER_ROWS


ADP_STATS = ("model", "init", "basis", "pre_convergence_s", "bellman_error", "rejected_updates", "iterations_total")


def row_setup(row: str) -> tuple[str, tuple[str, ...]]:
    """(controller spec, NAME=VALUE parameters) of a table row; any other controller spec is a row of its own."""
    if row in ROWS:
        return ROWS[row]
    try:
        return resolve(row).spec, ()
    except ControllerSpecError as exc:
        raise ValueError(
            f"unknown row {row!r}: choose from {', '.join(ROWS)} or give a controller spec ({exc})"
        ) from None


def noise_file(noise: str) -> Path | None:
    if noise not in NOISE:
        raise ValueError(f"noise must be one of {', '.join(NOISE)}, got {noise!r}")
    name = NOISE[noise]
    return plant_data(name) if name else None


def paper_scenario(
    noise: str = "none",
    seconds: float = SECONDS,
    plant_airframe: Path | None = None,
    params: tuple[str, ...] = (),
    span_jam: float | None = None,
):
    """The shipped paper scenario, ``seconds`` long, with the bench's noise setting, plant airframe file and
    extra NAME=VALUE vehicle parameters; ``span_jam``: the plant holds the span there whatever is commanded,
    and nothing tells the autopilot (its actuator monitor has to find it)."""
    from ..scenarios import load_scenario

    s = load_scenario("paper")
    plant = s.plant if noise_file(noise) is None else s.plant.with_changes(noise=load_settings(noise_file(noise)).noise)
    if span_jam is not None:
        if not 0.0 <= span_jam <= 1.0:
            raise ValueError(f"span_jam must be in [0, 1], got {span_jam!r}")
        plant = plant.with_changes(xi_fixed=float(span_jam))
    extra = tuple((p.split("=")[0], float(p.split("=")[1])) for p in params)
    s = replace(s, duration_s=seconds, plant=plant, vehicle_params=s.vehicle_params + extra)
    return s if plant_airframe is None else s.with_airframe(str(plant_airframe))


def cost(cols: dict, trim, seconds: float = SECONDS) -> dict:
    """J, settle time and final state of a paper-scenario flight from its truth-log columns, by the one
    metric extractor (``metrics``: all of them)."""
    s = paper_scenario(seconds=seconds)
    keep = cols["time_s"] <= seconds + 1e-9
    cols = {k: v[keep] for k, v in cols.items()}
    m = extract(cols, s, [trim])
    x = [float(cols[k][-1]) for k in ("V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m")]
    settle = m["settle_time_s"]
    return {
        "cost": m["J"],
        "final_state": x,
        "final_span": float(cols["span"][-1]),
        "final_error": {"airspeed_m_s": m["final_airspeed_error_m_s"], "alt_m": m["final_alt_error_m"]},
        "settle_time_s": None if settle != settle else settle,
        "samples": int(keep.sum()),
        "metrics": m,
    }


def fly_inprocess(
    row: str,
    noise: str,
    seconds: float = SECONDS,
    seed: int = 0,
    *,
    setup=None,
    plant_airframe: Path | None = None,
    model: Path | None = None,
) -> dict:
    """The row's controller flown by the vehicle against the plant, no MAVLink (:func:`gcs_tools.scenarios.fly`);
    truth-log columns. ``setup``: (controller, parameters) instead of the row's; ``plant_airframe``: the plant's
    airframe file (default its own); ``model``: the bundle the controller gets (default the shipped one)."""
    from ..scenarios import fly

    controller, extra = setup or row_setup(row)
    s = paper_scenario(noise, seconds, plant_airframe, tuple(extra))
    r = fly(s, controller, seed, model=model, trajectory=True)
    if r.metrics["failure_reason"].startswith("no trim"):  # as the controller's set_target says it
        raise TrimError(r.metrics["failure_reason"])
    return {
        "columns": r.trajectory,
        "trim": _trim(),
        "stats": r.stats,
        "step_time_ms": r.step_time_ms,
        "metrics": r.metrics,
        "wall_s": r.flight_wall_s,
        "realtime_factor": s.duration_s / r.flight_wall_s,
    }


def _trim():
    """The target's trim in the autopilot's own airframe file, as the benchmark takes it (nominal: the plant's)."""
    return (
        TrimCache(load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))).get(TARGET.airspeed_m_s, TARGET.alt_m, XI_E).trim
    )


def fly_mavlink(
    row: str,
    noise: str,
    seconds: float = SECONDS,
    seed: int = 0,
    *,
    setup=None,
    plant_airframe: Path | None = None,
    model: Path | None = None,
    spin_us: int | None = None,
) -> dict:
    """Plant and autopilot processes in lockstep, GUIDED to the target, truth log from the plant
    (``setup``, ``plant_airframe``, ``model``: as :func:`fly_inprocess`; ``spin_us``: both processes'
    ``--spin-us``, their default when None)."""
    from ..api import Sitl

    controller, extra = setup or row_setup(row)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        truth_path, stats_path, plant_stats = tmp / "truth.csv", tmp / "autopilot.json", tmp / "plant.json"
        plant_args = ["--max-steps", str(int(round(seconds / DT_S))), "--stats-json", str(plant_stats)]
        if noise_file(noise):
            plant_args += ["--config", str(noise_file(noise))]
        if plant_airframe is not None:
            plant_args += ["--airframe", str(plant_airframe)]
        autopilot_args = ["--stats-json", str(stats_path)]
        if spin_us is not None:
            plant_args += ["--spin-us", str(spin_us)]
            autopilot_args += ["--spin-us", str(spin_us)]
        if model is not None:
            autopilot_args += ["--model", str(model)]
        for p in (*NO_CLIPPING, *extra):
            autopilot_args += ["--param", p]
        with Sitl(
            controller=controller, seed=seed, plant_args=plant_args, autopilot_args=autopilot_args, truth_log=truth_path
        ) as sitl:
            # a benchmark waits out a loaded machine (seconds without telemetry); loss has tests of its own
            assert sitl.client is not None  # a Sitl connects its client unless told not to
            sitl.client.lost_after_s = None
            t0 = time.monotonic()
            sitl.guided_to(TARGET.airspeed_m_s, TARGET.alt_m)
            sitl.wait_plant_exit()  # the plant exits after --max-steps
            wall = time.monotonic() - t0
            sitl.autopilot.stop()  # writes --stats-json
        stats = json.loads(stats_path.read_text())
        cols = load_truth_log(truth_path)
        plant = json.loads(plant_stats.read_text()) if plant_stats.exists() else None
    design = load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))
    trim = TrimCache(design).get(TARGET.airspeed_m_s, TARGET.alt_m, XI_E).trim
    lat = stats["latency"]
    return {
        "columns": cols,
        "trim": trim,
        "stats": stats["controller"],
        "wall_s": wall,
        "latency_us": lat,
        "loop_cpu": stats.get("loop_cpu"),
        "spin": stats.get("spin"),
        "realtime_factor": seconds / wall,
        "plant_stats": plant,
        "step_time_ms": {
            "median": lat["median_us"] / 1e3,
            "p99": lat["p99_us"] / 1e3,
            "what": "sim-link state in to command out, in the autopilot",
        },
    }


def run(
    through: str = "mavlink",
    noise: str = "none",
    controllers=tuple(ROWS),
    plots: Path | None = None,
    seconds: float = SECONDS,
    log=lambda line: None,
    span_jam: float | None = None,
) -> dict:
    """Every row through the paper scenario; ``log`` gets a line before and after each flight. ``span_jam``: the
    plant's span jammed there, no word to the autopilot (:func:`paper_scenario`)."""
    from ..scenarios import fly

    if through not in ("mavlink", "inprocess"):
        raise ValueError(f"through must be mavlink or inprocess, got {through!r}")
    scenario = paper_scenario(noise, seconds, span_jam=span_jam)
    out, flights = {}, {}
    for k, name in enumerate(controllers, start=1):
        log(f"paper scenario ({through}, noise {noise}): {name} ({k}/{len(controllers)})")
        r = fly(scenario, name, 0, through=through, trajectory=True)
        flights[name] = r.trajectory
        m, s = r.metrics, r.stats or {}
        it = s.get("iterations") or {}
        settle = m["settle_time_s"]
        out[name] = {
            "cost": m["J"],
            "J_total": m["J_total"],
            "final_state": [
                float(r.trajectory[c][-1]) for c in ("V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m")
            ],
            "final_span": m["final_span"],
            "final_error": {"airspeed_m_s": m["final_airspeed_error_m_s"], "alt_m": m["final_alt_error_m"]},
            "settle_time_s": None if settle != settle else settle,
            "samples": len(r.trajectory["time_s"]),
            "metrics": m,
            "step_time_ms": r.step_time_ms,
            "fallbacks": int(s.get("fallbacks", 0)),
            "fallback_kinds": s.get("fallback_kinds"),
            "iterations": {"median": it.get("median"), "max": it.get("max")},
            "solver": s.get("solver"),
            "realtime_factor": seconds / r.flight_wall_s,
        }
        if controller_setup(name)[0] == "adp":
            out[name]["adp"] = {k: s.get(k) for k in ADP_STATS}
        log(f"  {name}: J {m['J']:.0f}, J_total {m['J_total']:.0f} in {r.wall_s:.1f} s wall")
    saving = {}
    for base in (BASELINE, FAIR_BASELINE):
        if base in out:
            saving[base] = {n: 100.0 * (1.0 - v["cost"] / out[base]["cost"]) for n, v in out.items() if n != base}
    coordinated = out[COORDINATED]["cost"] if COORDINATED in out else None
    vs_adp = {
        n: 100.0 * (1.0 - coordinated / v["cost"])
        for n, v in out.items()
        if coordinated is not None and controller_setup(n)[0] == "adp"
    }
    step_ratio = {
        n: {q: v["step_time_ms"][q] / out[BASELINE]["step_time_ms"][q] for q in ("median", "p99")}
        for n, v in out.items()
        if BASELINE in out
    }
    result = {
        "benchmark": "paper",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "through": through,
        "noise": noise,
        "span_jam": span_jam,
        "seconds": seconds,
        "target": [TARGET.airspeed_m_s, TARGET.alt_m],
        "xi_e": XI_E,
        "error_clipping": "off",
        "cost_weights": {"Qu": list(GAME_Q), "Ru": list(GAME_R)},
        "metric_keys": list(METRIC_KEYS),
        "controllers": out,
        "saving_vs_lqr_fixed_span_pct": saving.get(BASELINE, {}),
        "saving_vs_lqr_fixed_span_jw_pct": saving.get(FAIR_BASELINE, {}),
        "csdre_manifold_saving_vs_adp_pct": vs_adp,
        "step_time_ratio_vs_lqr_fixed_span": step_ratio,
        "paper_saving_pct": PAPER_SAVING_PCT,
        "paper_saving_vs_adp_pct": PAPER_SAVING_VS_ADP_PCT,
        "goal_saving_pct": GOAL_SAVING_PCT,
    }
    if plots is not None and flights:
        from ..plots import plot_comparison, trim_targets

        result["plots"] = [
            str(p) for p in plot_comparison(flights, plots, f"{through}, noise {noise}", trim_targets(_trim(), XI_E))
        ]
    return result


def _pct(v) -> str:
    return "-" if v is None else f"{v:.1f} %"


def markdown(r: dict) -> str:
    head = (
        "| controller | J | J_total | saving vs lqr_fixed_span | saving vs lqr_fixed_span_jw "
        "| settle (0.5 m/s, 1 m) | final V error | final h error | span at 0 / 1 (s) "
        "| step median / p99 (ms) | solve / update median (ms) | fallbacks | iterations median / max |"
        " x real time |"
    )
    jam = r.get("span_jam")
    jam = "" if jam is None else f", span jammed at {jam:g} in the plant (no word to the autopilot)"
    lines = [
        f"Paper scenario ({r['through']}, noise {r['noise']}{jam}), {r['date']}, {r['machine']['cpus']} CPUs: "
        f"J over {r['seconds']:g} s, error clipping off; J_total = J + the span's effort "
        f"(docs/metrics.md)",
        "",
        head,
        "|" + " --- |" * (head.count("|") - 1),
    ]
    fair = r.get("saving_vs_lqr_fixed_span_jw_pct", {})
    for name, c in r["controllers"].items():
        it, m = c["iterations"], c["metrics"]
        settle = "never" if c["settle_time_s"] is None else f"{c['settle_time_s']:.1f} s"
        its = "-" if it["median"] is None else f"{it['median']:g} / {it['max']}"
        solve = (c.get("solver") or {}).get("solve_time_median_s")
        row = (
            f"| {name} | {c['cost']:.0f} | {c['J_total']:.0f} | {_pct(r['saving_vs_lqr_fixed_span_pct'].get(name))} "
            f"| {_pct(fair.get(name))} | {settle} "
            f"| {c['final_error']['airspeed_m_s']:+.3f} m/s | {c['final_error']['alt_m']:+.2f} m "
            f"| {m['time_span_at_0_s']:.1f} / {m['time_span_at_1_s']:.1f} "
            f"| {c['step_time_ms']['median']:.3f} / {c['step_time_ms']['p99']:.3f} "
            f"| {'-' if solve is None else f'{solve * 1e3:.3f}'} | {c['fallbacks']} | {its} |"
        )
        row += f" {c['realtime_factor']:.1f} |"
        lines.append(row)
    lines += [
        "",
        f"Step time: {next(iter(r['controllers'].values()))['step_time_ms']['what']}. "
        f"The paper reports a {r['paper_saving_pct']} % saving of its coordinated controller over "
        f"fixed-span LQR; our goal was {r['goal_saving_pct']:g} %. lqr_fixed_span_jw is the fixed-span LQR "
        "designed with J's own weights: the saving against it is morphing's own.",
    ]
    ratios = r.get("step_time_ratio_vs_lqr_fixed_span", {})
    for name, pct in r.get("csdre_manifold_saving_vs_adp_pct", {}).items():
        q = ratios.get(name)
        budget = ", budget 2x" if r["through"] == "mavlink" else ", the vehicle's step"
        step = (
            ""
            if q is None
            else (
                f"; {name}'s step time is {q['median']:.2f}x / {q['p99']:.2f}x fixed-span LQR's (median / p99{budget})"
            )
        )
        verb = f"saves {pct:.1f} % of" if pct >= 0 else f"costs {-pct:.1f} % more than"
        lines.append(
            f"csdre_manifold {verb} {name}'s J (the paper: it saves "
            f"{r.get('paper_saving_vs_adp_pct', PAPER_SAVING_VS_ADP_PCT)} % against its ADP){step}."
        )
    return "\n".join(lines) + "\n"
