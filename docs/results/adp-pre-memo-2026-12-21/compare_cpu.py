"""Median CPU seconds per cell of each controller, before and after, and whether every cell's J and failure agree.

python compare_cpu.py before after  (two `morph-gcs campaign` folders of the same suite)"""

import csv
import statistics
import sys


def cells(folder):
    with open(f"{folder}/cells.csv") as f:
        return {(r["scenario"], r["seed"], r["airframe"], r["controller"]): r for r in csv.DictReader(f)}


before, after = cells(sys.argv[1]), cells(sys.argv[2])
assert before.keys() == after.keys(), "not the same cells"
same = sum(before[k]["J"] == after[k]["J"] and before[k]["failed"] == after[k]["failed"] for k in before)
print(f"{len(before)} cells; J and failed equal in {same}")
print("| controller | median CPU s per cell, before | after | after / before |")
print("| --- | --- | --- | --- |")
for c in sorted({k[3] for k in before}):
    b = statistics.median(float(before[k]["cpu_s"]) for k in before if k[3] == c)
    a = statistics.median(float(after[k]["cpu_s"]) for k in after if k[3] == c)
    print(f"| `{c}` | {b:.3f} | {a:.3f} | {a / b:.2f} |")
