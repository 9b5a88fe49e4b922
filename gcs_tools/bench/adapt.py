"""What the in-flight learning loop buys: the shipped model adapting over zenoh on an unknown aircraft.

One variant of the airframe (:mod:`morph_core.perturb`) as the plant; the autopilot on its nominal file
with the shipped (nominal-trained) model, GUIDED at the paper's target with the data campaign's
excitation, flown by ``flight_controller`` (default ``csdre_manifold``: the span moves with the game, between
the model's training spans; ``lqr_fixed_span`` holds it at 0.2); ``morph-learner`` adapting as it does by
default (the whole span map and the g residual refitted to the recent rows at whatever spans they were
flown, proposed to the vehicle, which accepts it only if it predicts its recent flight, at the spans
actually flown, better). The plant runs in real time at ``speedup`` (not lockstep: the learner works on the wall
clock, and in lockstep the flight would outrun it), so this benchmark is not bit-repeatable.

At each checkpoint (simulated seconds of adapted flight) the vehicle's model is fetched
(``model/current``) and the paper scenario flown with it in process on the same plant, J against the
plant's own trim. The offline reference: the same plant learned from a campaign, as in ``bench unknown``.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

from autopilot import DEFAULT_AIRFRAME as AUTOPILOT_AIRFRAME
from autopilot import data_path as autopilot_data
from autopilot.learning.bus import Keys
from autopilot.learning.defaults import default_bundle_path
from morph_core.airframe import load_airframe
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError, TrimError
from morph_core.perturb import airframe_toml
from morph_core.trim import trim_level

from ..api import Sitl
from ..learning.bus_tools import joined, query, verdict
from ..learning.plan import load_plan
from . import paper, unknown

VARIANT = "more-drag"
CHECKPOINTS_S = (0.0, 60.0, 180.0)
SPEEDUP = 4.0
ADAPT_EVERY_S = 10.0  # morph-learner's default
GOAL_WITHIN_PCT = 5.0
GOAL_ACCEPTED = 0.8  # at least this share of the proposals accepted
CONTROLLER = "csdre_manifold"  # flies the scenario
FLIGHT_CONTROLLER = "csdre_manifold"  # flies the adapted flight: the span moves


def _fly(snapshot: Path, plant_file: Path, truth) -> dict:
    try:
        r = paper.fly_inprocess(CONTROLLER, "none", setup=(CONTROLLER, ()), plant_airframe=plant_file, model=snapshot)
    except TrimError as exc:
        return {"no_trim": str(exc)}
    return {**paper.cost(r["columns"], truth), "fallbacks": int((r["stats"] or {}).get("fallbacks", 0))}


def adapted_flight(
    plant_file: Path,
    workdir: Path,
    checkpoints_s=CHECKPOINTS_S,
    speedup: float = SPEEDUP,
    adapt_every_s: float = ADAPT_EVERY_S,
    log=lambda line: None,
    controller: str = FLIGHT_CONTROLLER,
) -> tuple[list[dict], list[dict]]:
    """(snapshots [{t_s, path}], verdicts [{t_wall_s, accepted, reason, metrics, ...}]) of one adapted flight
    with ``controller`` flying it."""
    snaps = [{"t_s": 0.0, "path": str(default_bundle_path())}] if checkpoints_s and checkpoints_s[0] == 0 else []
    pending = [t for t in checkpoints_s if t > 0]
    verdicts: list[dict] = []
    t_start = time.monotonic()
    with Sitl(
        controller=controller,
        params=load_plan().excitation.params(7),
        seed=0,
        speedup=speedup,
        plant_args=["--airframe", str(plant_file)],
        learner=True,
        learner_args=["--adapt-every", str(adapt_every_s), "--retrain-every", "0"],
    ) as sitl:
        g, stack, keys = sitl.client, sitl.stack, Keys(1)
        assert g is not None and stack is not None  # a connected Sitl, inside its block
        g.lost_after_s = None  # a loaded machine stalls the real-time plant; the processes' liveness decides

        def on_status(sample):
            v = verdict(bytes(sample.payload.to_bytes()), None)
            if v is not None:
                verdicts.append({**v, "t_wall_s": time.monotonic() - t_start})

        with joined(sitl.autopilot.zenoh_locators) as session:
            sub = session.declare_subscriber(keys.model_status, on_status)
            try:
                sitl.guided_to(paper.TARGET.airspeed_m_s, paper.TARGET.alt_m)
                t0_ms = None
                while pending:
                    why = stack.dead()
                    if why:
                        raise MorphError(f"the adapted flight stopped: {why}")
                    g.recv(None, 0.2)
                    att = g.last.get("ATTITUDE")
                    if att is None:
                        continue
                    t0_ms = att.time_boot_ms if t0_ms is None else t0_ms
                    t = (att.time_boot_ms - t0_ms) / 1000.0
                    if t >= pending[0]:
                        path = workdir / f"model_{int(pending[0])}s.morph"
                        write_atomic(path, query(session, keys.model_current, 10.0, "vehicle"))
                        accepted = sum(1 for v in verdicts if v["accepted"])
                        log(
                            f"  {pending[0]:g} s of adapted flight: {accepted} updates accepted, "
                            f"{len(verdicts) - accepted} refused"
                        )
                        snaps.append({"t_s": pending.pop(0), "path": str(path), "verdicts": len(verdicts)})
            finally:
                sub.undeclare()
    return snaps, verdicts


def run(
    variant: str = VARIANT,
    checkpoints_s=CHECKPOINTS_S,
    speedup: float = SPEEDUP,
    adapt_every_s: float = ADAPT_EVERY_S,
    offline: bool = True,
    log=lambda line: None,
    flight_controller: str = FLIGHT_CONTROLLER,
) -> dict:
    """``flight_controller`` flies the adapted flight; the scenario is always flown with :data:`CONTROLLER`."""
    base = load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))
    unknown.check_family([variant])
    v = unknown.variant_of(variant, base)
    truth = trim_level(v.airframe, paper.TARGET.airspeed_m_s, paper.TARGET.alt_m, paper.XI_E)
    out = {
        "benchmark": "adapt",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "variant": variant,
        "how": v.how,
        "controller": CONTROLLER,
        "flight_controller": flight_controller,
        "speedup": speedup,
        "adapt_every_s": adapt_every_s,
        "checkpoints_s": list(checkpoints_s),
        "trim": truth.as_dict(),
    }
    with tempfile.TemporaryDirectory(prefix="morph-adapt-") as tmp_name:
        tmp = Path(tmp_name)
        plant_file = tmp / "airframe.toml"
        plant_file.write_text(airframe_toml(v))
        t0 = time.monotonic()
        snaps, verdicts = adapted_flight(plant_file, tmp, checkpoints_s, speedup, adapt_every_s, log, flight_controller)
        out["adapted_flight_wall_s"] = time.monotonic() - t0
        baseline = paper.fly_inprocess("lqr_fixed_span", "none", plant_airframe=plant_file)
        base_j = paper.cost(baseline["columns"], truth)["cost"]
        out["lqr_fixed_span_cost"] = base_j
        out["checkpoints"] = []
        for s in snaps:
            c = _fly(Path(s["path"]), plant_file, truth)
            upto = verdicts[: s.get("verdicts", 0)]
            errors = [vd["metrics"].get("current_error") for vd in upto if vd.get("metrics", {}).get("current_error")]
            row = {
                "t_s": s["t_s"],
                **c,
                "accepted": sum(1 for vd in upto if vd["accepted"]),
                "refused": sum(1 for vd in upto if not vd["accepted"]),
                "as_flown_error": errors[-1] if errors else None,
            }
            if "cost" in c:
                row["saving_pct"] = 100.0 * (1.0 - c["cost"] / base_j)
            out["checkpoints"].append(row)
            log(f"  after {s['t_s']:g} s: " + (f"J {c['cost']:.0f}" if "cost" in c else str(c)))
        out["verdicts"] = [
            {k: vd.get(k) for k in ("t_wall_s", "accepted", "reason", "metrics", "time_s")} for vd in verdicts
        ]
    if offline:
        log("  offline reference: a campaign on the same plant and training, as bench unknown")
        with tempfile.TemporaryDirectory(prefix="morph-adapt-offline-") as tmp_name:
            ref = unknown.run_variant(
                variant, Path(tmp_name), 0, rows=("lqr_fixed_span", CONTROLLER), log=log, through="inprocess"
            )
        c = ref.get("controllers", {}).get(CONTROLLER, {})
        out["offline"] = {k: c.get(k) for k in ("cost", "final_error", "settle_time_s", "saving_pct", "no_trim")}
        last = out["checkpoints"][-1] if out["checkpoints"] else {}
        if "cost" in c and "cost" in last:
            gap = 100.0 * (last["cost"] / c["cost"] - 1.0)
            share = last["accepted"] / max(1, last["accepted"] + last["refused"])
            out["goal"] = {
                "within_pct": GOAL_WITHIN_PCT,
                "gap_pct": gap,
                "after_s": last["t_s"],
                "accepted_share": share,
                "accepted_goal": GOAL_ACCEPTED,
                "met": gap <= GOAL_WITHIN_PCT and share >= GOAL_ACCEPTED,
            }
    return out


def markdown(r: dict) -> str:
    lines = [
        f"In-flight adaptation ({r['variant']}: {r['how']}), {r['date']}, {r['machine']['cpus']} CPUs: the "
        f"shipped model, the adapted flight flown by {r.get('flight_controller', r['controller'])}, "
        f"morph-learner adapting every {r['adapt_every_s']:g} s of data, plant "
        f"at {r['speedup']:g}x real time; the paper scenario flown in process with the vehicle's model at each "
        f"checkpoint ({r['controller']}), J against the plant's own trim (lqr_fixed_span on the nominal file: "
        f"{r['lqr_fixed_span_cost']:.0f})",
        "",
        "| adapted flight | J | saving vs lqr_fixed_span | final V error | final h error | updates accepted "
        "| refused | as-flown error (of the output scale) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in r["checkpoints"]:
        err = "-" if c["as_flown_error"] is None else f"{c['as_flown_error']:.4f}"
        if "cost" not in c:
            lines.append(f"| {c['t_s']:g} s | no trim | | | | {c['accepted']} | {c['refused']} | {err} |")
            continue
        lines.append(
            f"| {c['t_s']:g} s | {c['cost']:.0f} | {c['saving_pct']:.1f} % "
            f"| {c['final_error']['airspeed_m_s']:+.3f} m/s | {c['final_error']['alt_m']:+.2f} m "
            f"| {c['accepted']} | {c['refused']} | {err} |"
        )
    off = r.get("offline")
    if off and off.get("cost") is not None:
        lines.append(
            f"| offline (campaign + training) | {off['cost']:.0f} | {off['saving_pct']:.1f} % "
            f"| {off['final_error']['airspeed_m_s']:+.3f} m/s | {off['final_error']['alt_m']:+.2f} m | | | |"
        )
    g = r.get("goal")
    if g:
        share = g.get("accepted_share")
        lines += [
            "",
            f"After {g['after_s']:g} s of adapted flight J is {g['gap_pct']:+.1f} % from the offline "
            f"model's (goal: within {g['within_pct']:g} %)"
            + (
                ""
                if share is None
                else f", {100 * share:.0f} % of the proposals accepted (goal: at least "
                f"{100 * g['accepted_goal']:.0f} %)"
            )
            + f": {'met' if g['met'] else 'not met'}.",
        ]
    refused = [vd for vd in r.get("verdicts", []) if not vd.get("accepted")]
    if refused:
        lines += ["", "Refused proposals:", ""] + [f"- {vd.get('reason')}" for vd in refused[:20]]
    return "\n".join(lines) + "\n"
