"""Data campaign -> dataset -> training -> bundle -> evaluation, through the real SITL and CLIs."""

import json

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.learning.dataset import DatasetError, load_dataset, samples_from_flight
from gcs_tools.cli import main
from morph_core.airframe import load_airframe
from morph_core.longitudinal import control_matrix, drift

pytestmark = pytest.mark.slow  # a two-span campaign in SITL and two short trainings: about a minute


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two spans flown with a plan of the shipped model's own campaign (one band 4900-5100 m, 35-50 m/s, legs
    of 20 s), so that model is scored where it has data; through --plan."""
    import re

    from gcs_tools.learning.plan import DEFAULT_PLAN

    out = tmp_path_factory.mktemp("campaign")
    text = DEFAULT_PLAN.read_text().split("[[band]]")
    text = "[[band]]".join(text[:2])
    for key, value in (
        ("airspeed_min_m_s", 35.0),
        ("airspeed_max_m_s", 50.0),
        ("leg_s", 20.0),
        ("alt_min_m", 4900.0),
        ("alt_max_m", 5100.0),
    ):
        text = re.sub(rf"({key}\s*=\s*\{{ value = )[0-9.]+", rf"\g<1>{value}", text)
    text = re.sub(r"(share\s*=\s*\{ value = )[0-9.]+", r"\g<1>1.0", text)
    plan = out.parent / "plan.toml"
    plan.write_text(text)
    assert (
        main(
            [
                "collect",
                "--out",
                str(out),
                "--minutes-per-span",
                "1",
                "--spans",
                "0.2,0.8",
                "--seed",
                "3",
                "--plan",
                str(plan),
            ]
        )
        == 0
    )
    return out


def test_samples_recover_the_drift_from_a_known_trajectory():
    """y = xdot - g(x) u from logged states equals f_n where the truth is known (no plant)."""
    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    from morph_core.longitudinal import derivatives
    from sitl_plant.plant import rk4_step

    x, t, rows = (40.0, 0.1257, 0.1257, 0.0, 5000.0), 0.0, []
    for _k in range(600):
        u = (-0.289 + 0.02 * np.sin(0.7 * t), 42.6 + 5 * np.sin(0.3 * t))
        x = rk4_step(lambda y, u=u: derivatives(af, y, *u, 0.4), x, 0.01)
        t += 0.01
        rows.append((t, *x, *u, 0.4))
    a = np.array(rows)
    cols = dict(
        zip(
            ("time_s", "V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m", "elevator_rad", "throttle_pct", "span"),
            a.T,
        )
    )
    s = samples_from_flight(cols, af)
    truth = np.array([drift(af, xs, 0.4) for xs in s["x"]])
    assert np.max(np.abs(s["y"] - truth), axis=0) == pytest.approx(np.zeros(5), abs=2e-3)
    G = control_matrix(af, s["x"][0])
    assert s["y"][0] == pytest.approx(s["xdot"][0] - np.array(G) @ s["u"][0])


def test_collect_writes_a_dataset_and_resumes(dataset, capsys):
    spans = load_dataset(dataset)
    assert [d["xi"] for d in spans] == [0.2, 0.8]
    for d in spans:
        assert d["x"].shape[1] == 5 and len(d["t"]) > 2000  # of 6000 steps; those near input steps dropped
        assert np.allclose(d["xi_actual"], d["xi"])  # the plant held the span
        assert d["x"][:, 0].max() - d["x"][:, 0].min() > 3.0  # a spread of airspeeds, not one trim
    assert (
        main(
            [
                "collect",
                "--out",
                str(dataset),
                "--minutes-per-span",
                "1",
                "--spans",
                "0.2,0.8",
                "--seed",
                "3",
                "--plan",
                str(dataset.parent / "plan.toml"),
            ]
        )
        == 0
    )
    assert capsys.readouterr().out.count("already recorded") == 2


def test_altered_dataset_is_refused(dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    f = next(copy.glob("span_0.8.npz"))
    data = bytearray(f.read_bytes())
    data[-10] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="SHA-256"):
        load_dataset(copy)


def test_train_then_evaluate(dataset, tmp_path, capsys):
    bundle, report = tmp_path / "m.morph", tmp_path / "report"
    assert (
        main(
            [
                "train",
                "--data",
                str(dataset),
                "--out",
                str(bundle),
                "--report",
                str(report),
                "--iterations",
                "60",
                "--classifier-iterations",
                "30",
                "--polish",
                "20",
                "--compare",
                "--test-data",
                str(dataset),
            ]
        )
        == 0
    )
    rep = json.loads((report / "report.json").read_text())
    assert set(rep["held_out"]["spans"]) == {"0.2", "0.8"}
    for name in ("paper_preset", "alpha_0", "plain_f_of_x"):
        assert set(rep["comparisons"][name]) == {"0.2", "0.8"}
    assert rep["measurement"] == {"0.2": "specific_force", "0.8": "specific_force"}
    assert rep["layout"]["learned_rows"] == [0, 1, 3] and rep["span_effect"]["airframe"][0] < 0
    md = (report / "report.md").read_text()
    assert "reference network f(x, xi)" in md and "never saw" in md and "floor" in md and "paper_preset" in md
    assert (report / "fit.png").read_bytes()[:4] == b"\x89PNG" and "nRMSE" in md
    capsys.readouterr()
    assert main(["evaluate", "--bundle", str(bundle), "--data", str(dataset), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    for xi in ("0.2", "0.8"):
        s = ev["spans"][xi]
        assert len(s["nrmse"]) == 5 and s["samples"] > 0 and all(np.isfinite(s["nrmse"]))
        assert [r["adapt_samples"] for r in s["by_samples"]][:3] == [5, 10, 30]
        for case in ("no_adaptation", "reference", "floor"):
            assert len(s[case]["nrmse"]) == 5 and all(np.isfinite(s[case]["nrmse"]))
        # not clipped (model.span_estimate): a 60-iteration model may place a span a little outside 0..1
        assert np.isfinite(s["span_estimate"]["projection"]) and "classifier" in s["span_estimate"]
        assert abs(s["span_estimate"]["projection"] - float(xi)) < 0.5
    assert set(ev["summary"]) >= {"adapted", "no_adaptation", "reference", "floor", "by_samples", "span_error_max"}
    assert ev["bundle"]["sha256"] == rep["bundle"]["sha256"] and ev["bundle"]["features"] == 10
    assert ev["measurement"] == {"0.2": "specific_force", "0.8": "specific_force"}
    key = tmp_path / "key"
    key.write_bytes(b"k3y")
    assert main(["evaluate", "--bundle", str(bundle), "--data", str(dataset), "--key-file", str(key)]) == 2
    assert "not signed" in capsys.readouterr().err


def test_the_shipped_bundle_loads_and_scores(dataset, capsys):
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel

    model = LearnedModel.from_file(default_bundle_path())
    assert model.learned_rows == (0, 1, 3) and model.p == 10 and model.a.shape == (6, 30)
    assert list(model.xi) == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert model.meta["data_sha256"] and model.meta["config"]["iterations"] >= 1000
    assert main(["evaluate", "--data", str(dataset), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["bundle"]["sha256"] == model.digest
    # trained on other flights of the same spans: its as-flown error (RMSE over the model's own output scale,
    # which a steady flight's small std(y) does not inflate as it does nRMSE) within 2 % on V', alpha', q'
    from autopilot.learning.acceptance import as_flown_error
    from autopilot.learning.dataset import row_inputs

    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    for d in load_dataset(dataset):
        xi_s = np.full(len(d["t"]), d["xi"])
        assert as_flown_error(model, d["x"], xi_s, d["y"], model, row_inputs(d), af) < 0.02, d["xi"]
        assert abs(ev["spans"][f"{d['xi']:g}"]["span_estimate"]["projection"] - d["xi"]) < 0.02
    # the span effect the controllers use: within 10 % of the airframe's, with its sign
    se = ev["span_effect"]
    for learned, truth in zip(se["learned"], se["airframe"]):
        assert abs(learned - truth) <= 0.1 * abs(truth) + 1e-9


def test_atomic_writes_keep_normal_permissions(tmp_path):
    import os

    from morph_core.atomic import write_atomic

    p = tmp_path / "f.bin"
    write_atomic(p, b"x")
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask
    os.chmod(p, 0o600)
    write_atomic(p, b"y")
    assert p.stat().st_mode & 0o777 == 0o600
