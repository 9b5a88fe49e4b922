"""CPU time of in-process flights of the ADP rows (docs/performance.md, "The ADP rows").

    python -m gcs_tools.bench.adp_cost TAG SECONDS ROW[,ROW...] SCENARIO[,SCENARIO...] [REPEATS]

One JSON line per (row, scenario): the smallest ``time.process_time`` of ``REPEATS`` calls of
``fly`` (the whole call, with its set-up and the ADP's pre-convergence) at seed 0, the flight's J
and the learner's iteration counts. A 1 s flight first loads the row's kernels. To measure another
tree's code by the same loop, copy this file out of the package (its folder holds modules named
like the top-level packages) and run the copy with ``PYTHONPATH=TREE``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

USAGE = "usage: python -m gcs_tools.bench.adp_cost TAG SECONDS ROW[,ROW...] SCENARIO[,SCENARIO...] [REPEATS]"


def main(argv: list[str]) -> int:
    from morph_core.errors import MorphError

    try:
        return _run(argv)
    except (IndexError, ValueError, MorphError) as exc:  # bad arguments: one line, exit 2
        print(f"adp_cost: {exc or 'missing arguments'}; {USAGE}", file=sys.stderr)
        return 2


def _run(argv: list[str]) -> int:
    import math

    from gcs_tools.scenarios import fly, load_scenario
    from gcs_tools.scenarios.scenario import MAX_DURATION_S

    tag, seconds, rows, scenarios = argv[0], float(argv[1]), argv[2].split(","), argv[3].split(",")
    repeats = int(argv[4]) if len(argv) > 4 else 2
    if not (math.isfinite(seconds) and 0 < seconds <= MAX_DURATION_S and 1 <= repeats <= 100):
        raise ValueError(
            f"SECONDS must be in (0, {MAX_DURATION_S:g}] and REPEATS in [1, 100], got {argv[1]!r}, {repeats}"
        )
    for row in rows:
        fly(dataclasses.replace(load_scenario("paper"), duration_s=1.0), row, 0)
        for name in scenarios:
            s = dataclasses.replace(load_scenario(name), duration_s=seconds)
            best = float("inf")
            for _ in range(repeats):
                t = time.process_time()
                r = fly(s, row, 0)
                best = min(best, time.process_time() - t)
            out = dict(row=row, scenario=name, cpu_s=round(best, 4), flown_s=seconds, J=r.metrics["J"])
            out.update(failed=r.metrics["failed"], iterations=r.stats.get("iterations_total"))
            out.update(rejected=r.stats.get("rejected_updates"), fallbacks=r.stats.get("fallbacks"))
            print(tag, json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
