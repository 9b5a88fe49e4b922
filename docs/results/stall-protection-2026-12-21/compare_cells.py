"""Cell by cell, two campaigns' cells.csv over the same cells: the cells whose J or failure differ, and the
failures of each. Usage: python compare_cells.py BEFORE.csv AFTER.csv"""

import csv
import sys


def load(path):
    with open(path, newline="") as f:
        return {(r["scenario"], r["seed"], r["controller"]): r for r in csv.DictReader(f)}


def main(before_path, after_path):
    before, after = load(before_path), load(after_path)
    keys = sorted(before.keys() & after.keys(), key=lambda k: (k[0], int(k[1]), k[2]))
    same = [k for k in keys if before[k]["J"] == after[k]["J"] and before[k]["failed"] == after[k]["failed"]]
    print(f"{before_path} -> {after_path}: {len(keys)} cells in both, {len(same)} with the same J and verdict")
    print("scenario seed controller: J before -> after (change), failed before -> after, least airspeed (m/s)")
    for k in keys:
        if k in same:
            continue
        a, b = before[k], after[k]
        ja, jb = float(a["J"]), float(b["J"])
        va, vb = float(a["min_airspeed_m_s"]), float(b["min_airspeed_m_s"])
        print(
            f"{k[0]:22s} s{k[1]:>2s} {k[2]:18s} {ja:12.1f} -> {jb:12.1f} ({100 * (jb - ja) / ja:+6.2f} %)"
            f"  {a['failed']:>5s} -> {b['failed']:5s}  {va:.2f} -> {vb:.2f}"
        )
    for name, cells in (("before", before), ("after", after)):
        failed = [k for k in keys if cells[k]["failed"] == "True"]
        print(f"failures {name}: {len(failed)}")
        for k in failed:
            print(f"  {k[0]} seed {k[1]} {k[2]}: {cells[k]['failure_reason']}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
