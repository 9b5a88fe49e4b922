"""Trim and Jacobians against the paper's own numbers (Section V) and residuals."""

import json

import numpy as np
import pytest

from morph_core.errors import TrimError
from morph_core.longitudinal import derivatives
from morph_core.trim import jacobians, linearize, trim_level
from sitl_plant.cli import main

# Paper, Section V: Jacobian linearization at V = 40 m/s, h = 5000 m, xi = 0.2.
A_PAPER = np.array(
    [
        [-0.0353, 3.91, -9.8, 0, 7.54e-5],
        [-0.0127, -1.43, 2.14e-4, 0.95, 2.9e-5],
        [0, 0, 0, 1, 0],
        [-0.0614, -8.42, 0, -1.72, 1.32e-4],
        [-8.73e-4, -40, 40, 0, 0],
    ]
)
B_PAPER = np.array([[0, 0.0169], [-0.0822, -5.4e-5], [0, 0], [-4.2074, 0], [0, 0]])


@pytest.fixture(scope="module")
def lin(airframe):
    return linearize(airframe, 40.0, 5000.0, 0.2)


def test_trim_matches_design_values_and_has_tiny_residual(lin):
    t = lin.trim
    assert t.alpha_rad == pytest.approx(0.1257, abs=5e-5)
    assert t.theta_rad == t.alpha_rad  # level flight: gamma = 0
    assert t.elevator_rad == pytest.approx(-0.2890, abs=5e-5)
    assert t.throttle_pct == pytest.approx(42.62, abs=5e-3)
    assert t.residual < 1e-8


def test_trim_is_an_equilibrium_of_the_full_model(airframe, lin):
    d = derivatives(airframe, lin.trim.state, *lin.trim.inputs, 0.2)
    assert max(abs(v) for v in d) < 1e-8


def test_A_matches_paper_within_6_percent(lin):
    checked = 0
    for i in range(5):
        for j in range(5):
            if abs(A_PAPER[i, j]) <= 1e-3:
                continue
            if (i, j) == (3, 0):
                # The paper's -0.0614 is d(f_n)/dV alone: it leaves out the V^2
                # growth of the trim elevator's moment, d(g_n u_e)/dV. With it,
                # the moment balance at trim makes dq'/dV almost vanish (3.7e-4).
                continue
            assert lin.A[i, j] == pytest.approx(A_PAPER[i, j], rel=0.06), (i, j)
            checked += 1
    assert checked == 11


def test_A30_differs_because_paper_drops_the_trim_input_term(airframe, lin):
    """Differentiating the drift f_n only (no g_n u_e) reproduces the paper's entry."""
    x = lin.trim.state
    A_drift, _, _ = jacobians(airframe, x, (0.0, 0.0), 0.2)
    assert A_drift[3, 0] == pytest.approx(A_PAPER[3, 0], rel=0.02)
    assert A_drift[1, 0] == pytest.approx(A_PAPER[1, 0], rel=0.01)


def test_B_matches_paper_to_the_digits_it_prints(lin):
    def significant(x, digits):
        return float(f"{x:.{digits - 1}e}")

    for (i, j), digits in {(0, 1): 3, (1, 0): 3, (1, 1): 2, (3, 0): 5}.items():
        assert significant(lin.B[i, j], digits) == B_PAPER[i, j], (i, j)
    zero = B_PAPER == 0
    assert np.all(lin.B[zero] == 0)


def test_jacobian_matches_central_differences(airframe, lin):
    x, u = np.array(lin.trim.state), np.array(lin.trim.inputs)
    A_fd = np.empty((5, 5))
    for j in range(5):
        h = 1e-6 * max(1.0, abs(x[j]))
        e = np.zeros(5)
        e[j] = h
        A_fd[:, j] = (
            np.array(derivatives(airframe, x + e, *u, 0.2)) - np.array(derivatives(airframe, x - e, *u, 0.2))
        ) / (2 * h)
    assert np.allclose(lin.A, A_fd, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("V, h, xi", [(30, 3000, 0.0), (55, 7000, 1.0), (40, 5000, 0.6)])
def test_trim_residual_across_the_envelope(airframe, V, h, xi):
    assert trim_level(airframe, V, h, xi).residual < 1e-8


@pytest.mark.parametrize("V, h, xi", [(5, 5000, 0.2), (-3, 5000, 0.2), (40, 5000, 1.5), (40, 20000, 0.2)])
def test_no_trim_is_a_clear_error(airframe, V, h, xi):
    with pytest.raises(TrimError):
        trim_level(airframe, V, h, xi)


def test_cli_trim_json(capsys):
    assert main(["trim", "--airspeed", "40", "--altitude", "5000", "--xi", "0.2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"alpha_rad", "theta_rad", "elevator_rad", "throttle_pct", "residual"}
    assert doc["throttle_pct"] == pytest.approx(42.62, abs=5e-3)


def test_cli_linearize_json_shapes(capsys):
    assert main(["linearize", "--airspeed", "40", "--altitude", "5000", "--xi", "0.2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["state"] == ["V", "alpha", "theta", "q", "h"]
    assert doc["inputs"] == ["elevator", "throttle"]
    assert np.array(doc["A"]).shape == (5, 5)
    assert np.array(doc["B"]).shape == (5, 2)
    assert np.array(doc["B_xi"]).shape == (5, 1)
    assert doc["trim"]["residual"] < 1e-8


def test_cli_no_trim_prints_error_not_traceback(capsys):
    assert main(["trim", "--airspeed", "5", "--altitude", "5000", "--xi", "0.2", "--json"]) == 2
    captured = capsys.readouterr()
    assert "no level-flight trim" in captured.err
    assert "Traceback" not in captured.err
    assert captured.out == ""
