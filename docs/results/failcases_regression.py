"""The stall protection (TECS_UNDERSPD) and the actuator-bias estimate (ACT_BIAS_TAU) against the flights they
must not change (docs/controllers.md, "Failures and equilibria"): every default controller row, seed 0, in
process, on the paper, span-jam and turbulence scenarios, flown once as shipped and once with both off (the
path before them: with both off the step is the old one), CPU time of each flight beside the other's.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python docs/results/failcases_regression.py OUT.csv"""

import csv
import sys
import time
from dataclasses import replace

from gcs_tools.scenarios import fly, load_scenario

SCENARIOS = ("paper", "span-jam-0.2", "turbulence-moderate", "turbulence-light", "span-jam-0.5-climb")
ROWS = (
    "lqr_fixed_span",
    "lqr_fixed_span_jw",
    "lqr_span_input",
    "csdre_manifold",
    "csdre_paper",
    "sdre_coop",
    "adp",
    "lqr_learned",
)
OFF = (("TECS_UNDERSPD", 0.0), ("ACT_BIAS_TAU", 0.0))

with open(sys.argv[1], "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(
        ("scenario", "controller", "J_before", "J_now", "failure_before", "failure_now", "cpu_s_before", "cpu_s_now")
    )
    for name in SCENARIOS:
        s = load_scenario(name)
        off = replace(s, vehicle_params=s.vehicle_params + OFF)
        for row in ROWS:
            out = []
            for sc in (off, s):
                t0 = time.process_time()
                m = fly(sc, row, 0).metrics
                out.append((m["J"], m["failure_reason"], time.process_time() - t0))
            (jb, fb, cb), (jn, fn, cn) = out
            w.writerow((name, row, f"{jb:.6g}", f"{jn:.6g}", fb, fn, f"{cb:.2f}", f"{cn:.2f}"))
            f.flush()
            print(name, row, f"{jb:.6g}", f"{jn:.6g}", fb or "-", fn or "-", flush=True)
