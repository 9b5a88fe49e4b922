"""J and failure of the fast rows, seed 0, in process, on the shaped and noisy classes the two failure-case changes
were not re-flown for (docs/controllers.md), beside the 2026-12-20 campaigns' cell of the same seed.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python docs/results/failcases_others.py > OUT.txt"""

import csv
import glob

from gcs_tools.scenarios import fly, load_scenario

old = {}
for path in glob.glob("docs/results/controllers-campaigns-2026-12-20/*/cells.csv"):
    with open(path) as f:
        for r in csv.DictReader(f):
            if r["seed"] == "0":
                old[(r["scenario"], r["controller"])] = (float(r["J"]), r["failure_reason"])
for name in (
    "speed-step-30-50",
    "climb-descent-200",
    "combined-step",
    "low-speed-high-alpha",
    "noise-30pct",
    "gust-1cos",
    "wind-shear",
):
    for row in ("lqr_fixed_span", "lqr_fixed_span_jw", "lqr_span_input"):
        m = fly(load_scenario(name), row, 0).metrics
        print(name, row, f"{m['J']:.6g}", m["failure_reason"] or "-", "| 2026-12-20:", old.get((name, row)), flush=True)
