"""The learning-loop transport benchmark runs end to end (its numbers are for the README, not checked here)."""

import shutil

from gcs_tools.bench import bus


def test_bus_benchmark_measures_every_setup():
    r = bus.run(batches=20, queries=5)
    for name in ("direct", "router", "secured"):
        m = r["setups"][name]
        if m is None:
            assert name == "secured" and shutil.which("openssl") is None
            continue
        assert m["flight_batch"]["n"] == 20 and m["model_current"]["n"] == 5
        assert 0 < m["flight_batch"]["median_ms"] <= m["flight_batch"]["p99_ms"]
    if r["setups"]["secured"] is not None:
        assert set(r["ratios"]) == {"flight_batch", "model_current"}
    text = bus.markdown(r)
    assert "secured router" in text and text.count("\n|") >= 4
