"""Figures a paper can use: 300 dpi PNG, PDF and SVG on request, lines that stay apart where values coincide,
symbols and SI units on the axes, the clock on the x axis, labelled fit plots, no run details in titles."""

from __future__ import annotations

import re
import struct

import numpy as np
import pytest

from gcs_tools.plots import (
    CONTROL_PANELS,
    PALETTE,
    PNG_DPI,
    STATE_PANELS,
    FlightSeries,
    figure_paths,
    plot_comparison,
    plot_fit,
    plot_flight,
)


def columns(n: int = 200, offset: float = 0.0) -> dict[str, np.ndarray]:
    t = np.linspace(0.0, 20.0, n)
    return {
        "time_s": t,
        "V_m_s": 40 + offset + np.sin(t),
        "alpha_rad": 0.12 + 0 * t,
        "theta_rad": 0.12 + 0 * t,
        "q_rad_s": 0 * t,
        "alt_m": 5000 + t,
        "elevator_rad": -0.29 + 0 * t,
        "throttle_pct": 42 + 0 * t,
        "span": 0.2 + 0 * t,
    }


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def png_dpi(path) -> float:
    data = path.read_bytes()
    at = data.index(b"pHYs")
    ppm_x, _, unit = struct.unpack(">IIB", data[at + 4 : at + 13])
    assert unit == 1  # per metre
    return ppm_x * 0.0254


def test_a_flight_figure_is_300_dpi_png_and_vector_pdf_and_svg_on_request(tmp_path):
    out = plot_flight(columns(), tmp_path / "f.png", "t", formats=("pdf", "svg"))
    assert out == tmp_path / "f.png"
    assert png_dpi(out) == pytest.approx(PNG_DPI, rel=0.01)
    assert png_size(out)[0] > 1500, "880 px wide is not print resolution"
    assert (tmp_path / "f.pdf").read_bytes()[:5] == b"%PDF-"
    svg = (tmp_path / "f.svg").read_text()
    assert "<svg" in svg and "truth time (s)" in svg, "the x axis names its clock"
    assert figure_paths(tmp_path / "f.pdf", ("png", "pdf")) == [tmp_path / "f.pdf", tmp_path / "f.png"]
    with pytest.raises(ValueError, match="png, .pdf or .svg"):
        plot_flight(columns(), tmp_path / "f.jpg")


def test_axis_labels_carry_symbols_and_si_units():
    labels = dict(STATE_PANELS + CONTROL_PANELS)
    for key, symbol, unit in (
        ("V_m_s", "$V$", "(m/s)"),
        ("alpha_rad", r"$\alpha$", "(rad)"),
        ("theta_rad", r"$\theta$", "(rad)"),
        ("q_rad_s", "$q$", "(rad/s)"),
        ("alt_m", "$h$", "(m)"),
        ("elevator_rad", r"$\delta_e$", "(rad)"),
        ("throttle_pct", r"$\delta_t$", "(%)"),
        ("span", r"$\xi$", "(–)"),
    ):
        assert symbol in labels[key] and labels[key].endswith(unit), labels[key]
        assert "xi" not in labels[key].replace(r"\xi", ""), "a spelled-out symbol"


def test_telemetry_series_keep_their_own_samples_on_the_vehicle_clock(tmp_path):
    sparse = FlightSeries(
        {"V_m_s": (np.array([0.0, 2.0, 4.0]), np.array([40.0, 41.0, 42.0]))}, "vehicle time since arming (s)"
    )
    svg = tmp_path / "t.svg"
    plot_flight(sparse, svg)
    assert "vehicle time since arming (s)" in svg.read_text()


def test_coinciding_controllers_stay_apart_and_titles_carry_no_run_details(tmp_path):
    """lqr_span_input and lqr_learned fly the same J: both must be visible, in colour and in greyscale."""
    flights = {name: columns() for name in ("lqr_span_input", "lqr_learned")}
    flights["lqr_fixed_span"] = columns(offset=1.0)
    paths = plot_comparison(flights, tmp_path, "mavlink, noise none", formats=("svg", "png"))
    assert sorted(p.name for p in paths) == ["controls.png", "controls.svg", "states.png", "states.svg"]
    svg = (tmp_path / "states.svg").read_text()
    assert "mavlink, noise none" not in svg.split("<metadata>")[-1].split("</metadata>")[-1], (
        "the setup belongs to the file's metadata, not on the figure"
    )
    dashes = set(re.findall(r"stroke-dasharray: ([\d.,\s]+);", svg))
    assert len(dashes) >= 2, "the controllers' lines differ only in colour"
    colours = {c.upper() for c in re.findall(r"stroke: (#[0-9a-fA-F]{6})", svg)}
    assert {PALETTE[0], PALETTE[1], PALETTE[2]} <= colours
    assert "#FF0000" not in colours and "#8C564B" not in colours, "red beside brown"


def test_the_fit_plot_names_its_axes_units_and_spans(tmp_path):
    t = np.linspace(0, 10, 50)
    y = np.stack([np.sin(t + k) for k in range(5)], axis=1)
    panels = [{"xi": xi, "t_s": t, "measured": y, "predicted": 0.9 * y} for xi in (0.0, 0.6)]
    out = plot_fit(panels, tmp_path / "fit.svg", formats=("png",))
    svg = out.read_text()
    for text in ("flight time (s)", "measured against predicted", "measured"):
        assert text in svg, text
    assert (tmp_path / "fit.png").exists()


def test_the_repository_files_agree_with_the_package():
    """LICENSE and CITATION.cff say what pyproject.toml says (licence, version), and cite the paper."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    project = (root / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', project, re.M).group(1)
    assert re.search(r'^license = "MIT"', project, re.M)
    assert (root / "LICENSE").read_text().startswith("MIT License")
    cff = (root / "CITATION.cff").read_text()
    assert re.search(r"^cff-version: 1\.2\.0$", cff, re.M) and re.search(rf"^version: {re.escape(version)}$", cff, re.M)
    assert re.search(r"^license: MIT$", cff, re.M) and "Coupled State-Dependent Riccati Equations" in cff
    assert "## [Unreleased]" in (root / "CHANGELOG.md").read_text()
