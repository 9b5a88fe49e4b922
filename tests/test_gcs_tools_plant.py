"""The plant-facing tools: the open-loop demo and the plant benchmark, called as CLIs."""

import functools
import json

import pytest

from gcs_tools.cli import main
from sitl_plant.recorder import load_truth_log

pytestmark = pytest.mark.process


def test_openloop_flies_and_plots(tmp_path, capsys):
    assert main(["openloop", "--out", str(tmp_path), "--duration", "5"]) == 0
    out = capsys.readouterr().out
    assert "open-loop" in out and "wrote" in out
    truth = load_truth_log(tmp_path / "openloop_truth.csv")
    assert truth["time_s"][-1] == pytest.approx(5.0)
    png = (tmp_path / "openloop.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_plant_writes_json_and_markdown(tmp_path, capsys):
    j, md = tmp_path / "b.json", tmp_path / "b.md"
    assert main(["bench", "plant", "--steps", "400", "--json", str(j), "--markdown", str(md)]) == 0
    r = json.loads(j.read_text())["plant"]
    assert r["in_process"]["plant_own_steps_per_s"] > 0
    udp = r["udp_lockstep"]
    # sizes only: which share of a round trip the plant takes depends on how busy the machine is
    assert udp["steps"] == 400 and udp["plant_busy_us"] > 0 and udp["round_trip_us"] > 0
    assert "| lockstep over UDP, round trip |" in md.read_text()


@pytest.mark.slow
def test_bench_learning_small(tmp_path, capsys, monkeypatch):
    from gcs_tools.bench import learning as bench_learning

    monkeypatch.setattr(bench_learning, "MINUTES_PER_SPAN", 0.2)
    monkeypatch.setattr(bench_learning, "UNSEEN_SPANS", (0.5,))
    monkeypatch.setattr(bench_learning, "UNSEEN_MINUTES", 0.2)
    monkeypatch.setattr(bench_learning, "TIMED_SAMPLES", 1200)
    # short phases: this checks the benchmark's plumbing, not the model
    monkeypatch.setattr(
        bench_learning,
        "DaimlConfig",
        functools.partial(bench_learning.DaimlConfig, classifier_iterations=50, polish_iterations=10),
    )
    j = tmp_path / "b.json"
    assert main(["bench", "learning", "--iterations", "20", "--json", str(j)]) == 0
    r = json.loads(j.read_text())["learning"]
    assert r["samples"] > 300 and r["daiml_and_classifier_s"] > 0 and r["timed"]["samples"] == 1200
    assert set(r["report"]["held_out"]["spans"]) == {"0", "0.2", "0.4", "0.6", "0.8", "1"}
    assert set(r["report"]["unseen_spans"]["spans"]) == {"0.5"}
    assert {"training_s_on_30000_samples", "trained_adapted_nrmse_max", "unseen_span_error_max"} <= set(r["goals"])
    assert "Learning benchmark" in capsys.readouterr().out
