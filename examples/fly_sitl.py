"""Fly an outside controller through the whole SITL (plant and autopilot processes, MAVLink, lockstep).

    python examples/fly_sitl.py                              # the example controller, the paper's scenario
    python examples/fly_sitl.py --controller examples/pid_controller.py:CascadedPd --seconds 20

The Python API starts a plant and an autopilot on free loopback ports; the autopilot is started with
``--controller SPEC`` (CTRL_TYPE -1) and flies the scenario in GUIDED; leaving the block stops both.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from autopilot.controllers import controller_spec
from gcs_tools import Sitl

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--controller",
        type=controller_spec,
        default=f"{HERE / 'pid_controller.py'}:CascadedPd",
        metavar="SPEC",
        help="a controller spec (default: the example controller)",
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds (default 60)")
    args = ap.parse_args(argv)
    with Sitl(controller=args.controller) as sitl:
        result = sitl.fly_scenario(seconds=args.seconds)
    settle = "never" if result.settle_time_s is None else f"{result.settle_time_s:.1f} s"
    print(
        f"{args.controller} through MAVLink: J over {result.seconds:g} s = {result.cost:.0f}, "
        f"final V error {result.final_error['airspeed_m_s']:+.3f} m/s, h error {result.final_error['alt_m']:+.2f} m, "
        f"settled after {settle}; {len(result.truth['time_s'])} truth rows"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
