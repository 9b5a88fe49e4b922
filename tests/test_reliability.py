"""The sim link under loss and load, and the control loop under GCS floods (real-time flights).

Verdicts here never depend on machine speed: lockstep truth logs must be bit-identical, and a
flood must not change the flight (a starved control loop shows as a failsafe and a lost
altitude). Speed and the gaps between control steps are reported by ``morph-gcs bench
reliability``, not asserted.
"""

import numpy as np
import pytest

from gcs_tools.bench.impair import Impairment
from gcs_tools.bench.reliability import identical_logs, lockstep_flight, realtime_flight

pytestmark = [pytest.mark.process, pytest.mark.slow]


def test_lossy_sim_link_changes_speed_never_the_flight(tmp_path):
    """20 % loss, 5 % duplication and 5 % reordering each way: the same truth log, bit for bit."""
    clean = lockstep_flight(tmp_path / "clean", controller="lqr_span_input", seconds=10.0)
    lossy = lockstep_flight(
        tmp_path / "lossy",
        controller="lqr_span_input",
        seconds=10.0,
        impairment=Impairment(loss=0.2, duplicate=0.05, reorder=0.05, seed=3),
    )
    counts = lossy["impairment"]
    assert counts["dropped"] > 100 and counts["duplicated"] > 20 and counts["delayed"] > 20
    assert lossy["stats"]["sim_link"]["resends"] > 100
    assert identical_logs(clean["columns"], lossy["columns"])
    assert len(clean["columns"]["time_s"]) == 1001


def test_lockstep_is_exact_beside_cpu_hogs(tmp_path):
    """The game controller (Nash solve per step) with the paper noise: idle and loaded runs agree exactly."""
    idle = lockstep_flight(tmp_path / "idle", seconds=20.0, noise="paper")
    loaded = lockstep_flight(tmp_path / "loaded", seconds=20.0, noise="paper", hogs=2)
    assert identical_logs(idle["columns"], loaded["columns"])
    assert idle["stats"]["controller"]["fallbacks"] == loaded["stats"]["controller"]["fallbacks"]
    counts = lambda r: {k: v for k, v in r["stats"]["controller"]["solver"].items() if "time" not in k}
    assert counts(idle) == counts(loaded)  # solves, cold starts, iterations: all but wall times


def test_polling_for_the_peer_or_sleeping_flies_the_same_lockstep_flight(tmp_path):
    """Both ends poll their socket a while before they sleep (morph_core.spinwait): how a process
    waits changes no datagram it reads, so the truth log is the one of a flight that always sleeps."""
    sleeping = lockstep_flight(tmp_path / "sleep", seconds=5.0, noise="paper", spin_us=0)
    polling = lockstep_flight(tmp_path / "poll", seconds=5.0, noise="paper", spin_us=5000)
    assert identical_logs(sleeping["columns"], polling["columns"])
    for run, polled in ((sleeping, False), (polling, True)):
        # the first wait always polls when there is a budget; a busy machine may make it rest afterwards
        assert (run["stats"]["spin"]["spins"] > 0) is polled
        assert (run["plant_stats"]["spin"]["spins"] > 0) is polled
    assert polling["stats"]["spin"]["budget_us"] == 5000.0


@pytest.mark.parametrize("attack", ["packed", "random"])
def test_a_gcs_flood_does_not_change_a_real_time_flight(tmp_path, attack):
    r = realtime_flight(tmp_path / attack, attack, seconds=16.0)
    assert r["sent"] > 0
    assert 3 in r["reached"], f"mission not completed under the {attack} flood: reached {r['reached']}"
    alt = r["columns"]["alt_m"][1:]
    assert np.nanmax(np.abs(alt - 5000.0)) < 0.5, "the flood moved the aircraft"
    # A starved plant process (another process, on a loaded machine) trips the plant-silence failsafe
    # whatever the flood does, so that one is not the flood's verdict here: the gaps between control
    # steps under a flood are timed by `morph-gcs bench reliability` instead. Any other failsafe is.
    machine = ("plant silent", "plant data back")
    said = [t for t in r["statustexts"] if not t.lower().startswith(machine)]
    assert not [t for t in said if "failsafe" in t.lower() or "lost" in t.lower()], said
