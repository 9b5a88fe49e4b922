"""``morph-gcs collect``: the data campaign, fixed-span flights through the real MAVLink path.

For each span the plant holds the span (``--xi-fixed``) and flies the sorties of the campaign plan
(:mod:`.plan`): one per altitude band, started at the file's level trim there, the autopilot flying AUTO
through the sortie's legs with random excitation added to its controller (the fixed-span LQR at the held
span) and logging every control step. Each log is turned into (x, u, xi, xdot, y, specific force) samples;
a span's sorties are stored together, their times one after the other, each sample with its sortie's index.
Resumable: spans already recorded with the same settings (plan, length, seed, plant) are skipped.
"""

from __future__ import annotations

import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.flightlog import load_flight_log
from autopilot.learning.dataset import measurement_of, read_meta, samples_from_flight, save_span, span_key
from morph_core.airframe import load_airframe
from morph_core.errors import MorphError

from ..api import Sitl
from .plan import CampaignPlan, Sortie, load_plan, mission, sorties

DEFAULT_SPANS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
SORTIE_GAP_S = 1.0  # between two sorties' times in a span's samples (a segment break)
STEP_S = 0.01


def excitation_seed(seed: int, span_index: int, band_index: int) -> int:
    """EXC_SEED of a sortie: every (campaign seed, span, band) its own draw."""
    return (int(seed) * 100 + span_index * 10 + band_index) % 1_000_001


def fly_sortie(
    sortie: Sortie, plan: CampaignPlan, seed: int, workdir: Path, log=print, plant_airframe: Path | None = None
) -> Path:
    """One sortie; returns the autopilot's flight log. ``plant_airframe``: the plant flies this airframe
    file (the autopilot keeps its own)."""
    xi = sortie.xi
    flight = workdir / f"flight_{span_key(xi)}_{sortie.band}.npz"
    steps = int(round(sortie.duration_s / STEP_S))
    plant = [] if plant_airframe is None else ["--airframe", str(plant_airframe)]
    # the fixed-span controller at the held span, whatever the vehicle's default controller is
    with Sitl(
        controller="lqr_fixed_span",
        params={**plan.excitation.params(seed), "LQR_XI": xi},
        seed=seed,
        plant_args=[*sortie.plant_args(), "--max-steps", str(steps), *plant],
        autopilot_args=["--flight-log", str(flight)],
    ) as sitl:
        g, stack = sitl.client, sitl.stack
        assert g is not None and stack is not None  # a connected Sitl, inside its block
        # lockstep: the vehicle falls silent whenever the plant does (its last step, or a loaded machine), so
        # the processes' own liveness decides, not the wall-clock silence
        g.lost_after_s = None
        g.mission_upload(mission(sortie, plan.leg_s))
        g.set_mode("AUTO")
        g.arm()
        last = -1
        while sitl.plant.alive():
            why = stack.dead()
            if why and sitl.plant.alive():
                raise MorphError(f"span {xi:g}, {sortie.band} band: the flight stopped: {why}")
            g.recv(None, 0.2)
            att = g.last.get("ATTITUDE")
            pct = max(0, int(100 * g.flight_time_s(att.time_boot_ms) / sortie.duration_s)) if att else 0
            if pct // 25 != last:
                last = pct // 25
                log(f"  span {xi:g}, {sortie.band} band: {min(pct, 100):3d} %")
        sitl.autopilot.stop()  # writes the flight log
    return flight


def fly_span(
    xi: float,
    span_index: int,
    plan: CampaignPlan,
    seed: int,
    workdir: Path,
    airframe,
    log=print,
    plant_airframe: Path | None = None,
) -> tuple[dict, list[dict], list[str]]:
    """Every sortie of one span: (samples of all of them, one record per sortie, bands left out)."""
    planned, skipped = sorties(plan, airframe, xi, seed, span_index)
    if not planned:
        raise MorphError(f"span {xi:g}: no band of the plan can be flown ({'; '.join(skipped)})")
    parts, records, offset = [], [], 0.0
    for k, sortie in enumerate(planned):
        flight = fly_sortie(sortie, plan, excitation_seed(seed, span_index, sortie.index), workdir, log, plant_airframe)
        cols = load_flight_log(flight)
        samples = samples_from_flight(cols, airframe, measurement=measurement_of(cols))
        samples["t"] = samples["t"] + offset
        samples["sortie"] = np.full(len(samples["t"]), float(k))
        offset = float(cols["time_s"][-1]) + offset + SORTIE_GAP_S if len(cols["time_s"]) else offset
        parts.append(samples)
        records.append(
            {
                "band": sortie.band,
                "duration_s": sortie.duration_s,
                "samples": int(len(samples["t"])),
                "airspeed_range_m_s": list(sortie.airspeed_range_m_s),
                "start": {"airspeed_m_s": sortie.start.airspeed_m_s, "alt_m": sortie.start.alt_m},
                "measurement": measurement_of(cols),
            }
        )
    keys = set.intersection(*(set(p) for p in parts))
    return {k: np.concatenate([p[k] for p in parts]) for k in sorted(keys)}, records, skipped


def collect(
    out: Path,
    spans=DEFAULT_SPANS,
    minutes_per_span: float | None = None,
    seed: int = 0,
    log=print,
    plant_airframe: Path | None = None,
    plan: CampaignPlan | None = None,
) -> dict:
    """The campaign into ``out``: ``plan`` (default: the shipped one) with ``minutes_per_span`` (default: the
    plan's). ``plant_airframe``: the plant flies this airframe file instead of its own (an aircraft that
    differs from the autopilot's file, which still computes y with its own g)."""
    plan = plan or load_plan()
    if minutes_per_span is not None:
        plan = plan.scaled(minutes_per_span)
    out.mkdir(parents=True, exist_ok=True)
    airframe = load_airframe(data_path(DEFAULT_AIRFRAME))
    settings = {"minutes": plan.minutes_per_span, "seed": seed, "plan_sha256": plan.sha256}
    if plant_airframe is not None:
        load_airframe(plant_airframe)  # a bad file is refused before any flight
        settings["plant_airframe_sha256"] = hashlib.sha256(Path(plant_airframe).read_bytes()).hexdigest()
    done = read_meta(out)["spans"] if (out / "dataset.json").exists() else {}
    for i, xi in enumerate(spans):
        prior = done.get(span_key(xi))
        if (
            prior
            and all(prior.get(k) == v for k, v in settings.items())
            and prior.get("plant_airframe_sha256") == settings.get("plant_airframe_sha256")
            and prior.get("measurement") == "specific_force"
        ):
            log(f"span {xi:g}: already recorded ({prior['samples']} samples), skipped")
            continue
        t0 = time.monotonic()
        with tempfile.TemporaryDirectory() as tmp:
            samples, records, skipped = fly_span(xi, i, plan, seed, Path(tmp), airframe, log, plant_airframe)
        for line in skipped:
            log(f"  {line}")
        measurement = "specific_force" if "specific_force" in samples else "derivative"
        entry = save_span(out, xi, samples, {**settings, "sorties": records, "skipped": skipped}, measurement)
        x = samples["x"]
        log(
            f"span {xi:g}: {entry['samples']} samples from {len(records)} sorties in {time.monotonic() - t0:.1f} s "
            f"wall; V {x[:, 0].min():.1f}..{x[:, 0].max():.1f} m/s, h {x[:, 4].min():.0f}..{x[:, 4].max():.0f} m, "
            f"alpha {x[:, 1].min():.3f}..{x[:, 1].max():.3f} rad"
        )
    return read_meta(out)
