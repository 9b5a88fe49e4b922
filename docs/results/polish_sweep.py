"""How many L-BFGS polish steps the unknown-aircraft models need (docs/learning.md, "The polish"): one data
campaign per variant (what ``bench unknown`` flies: 1.5 min per span, the shipped plan), then DAIML on it with
``bench unknown``'s settings (1200 meta-iterations, no classifier) and each polish count, scored held out and on
the training blocks against the true-g floor (the variant's own file, which the benchmark knows).

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python docs/results/polish_sweep.py VARIANT SEED WORKDIR OUT.jsonl N [N ...]
(for example ``weak-pitch 21 /tmp/wp out.jsonl 80 200 400 800``); the campaign in WORKDIR is reused if there."""

import json
import sys
import time
from pathlib import Path

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.learning.daiml import DaimlConfig
from autopilot.learning.dataset import load_dataset
from autopilot.learning.evaluate import hold_out, score
from autopilot.learning.model import LearnedModel
from gcs_tools.bench.unknown import variant_of
from gcs_tools.bench.unknown_defaults import ITERATIONS, MINUTES_PER_SPAN
from gcs_tools.learning.collect import DEFAULT_SPANS, collect
from gcs_tools.learning.train import airframe_truth, train
from morph_core.airframe import load_airframe
from morph_core.perturb import airframe_toml


def rows(per_row: dict) -> dict:
    """row -> (model nRMSE, floor nRMSE, ratio), max over spans."""
    return {k: (v["adapted_max"], v["floor_max"], v["ratio"]) for k, v in per_row.items()}


spec, seed, work, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
design = load_airframe(data_path(DEFAULT_AIRFRAME))
plant_file = work / "airframe.toml"
if not (work / "data").exists():
    work.mkdir(parents=True, exist_ok=True)
    plant_file.write_text(airframe_toml(variant_of(spec, design)))
    collect(work / "data", DEFAULT_SPANS, MINUTES_PER_SPAN, seed=seed, log=lambda s: None, plant_airframe=plant_file)
plant = load_airframe(plant_file)
training = [hold_out(d)[0] for d in load_dataset(work / "data")]
for polish in map(int, sys.argv[5:]):
    cfg = DaimlConfig(iterations=ITERATIONS, polish_iterations=polish, classifier_iterations=0)
    t0 = time.monotonic()
    bundle = work / f"model-polish{polish}.morph"
    report = train(work / "data", bundle, cfg, log=lambda s: None, reference=False, airframe=plant)
    wall_s = time.monotonic() - t0
    on_training = score(LearnedModel.from_file(bundle), training, truth=airframe_truth(plant), airframe=design)
    result = {
        "variant": spec,
        "campaign_seed": seed,
        "polish": polish,
        "train_wall_s": round(wall_s, 1),
        "held_out": rows(report["held_out"]["summary"]["per_row"]),
        "training_blocks": rows(on_training["summary"]["per_row"]),
        "g_residual": report["g_residual"],
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }
    with out.open("a") as f:
        f.write(json.dumps(result) + "\n")
    print(json.dumps(result))
