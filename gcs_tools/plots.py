"""PNG plots of flights (states, controls, span) with matplotlib's file-only backend.

Targets are drawn dashed: a number is a constant (the paper scenario's trim),
a pair of arrays (times, values) a step that holds each value from its time
on (a mission's targets). Marks are dotted vertical lines with a label, e.g.
where mission items were reached.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on SITL machines
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STATE_PANELS = (("V_m_s", "airspeed V (m/s)"), ("alpha_rad", "angle of attack (rad)"),
                ("theta_rad", "pitch theta (rad)"), ("q_rad_s", "pitch rate q (rad/s)"),
                ("alt_m", "altitude h (m)"))
CONTROL_PANELS = (("elevator_rad", "elevator (rad)"), ("throttle_pct", "throttle (%)"),
                  ("span", "span ratio xi"))
TARGET_STYLE = {"color": "black", "ls": "--", "lw": 0.9, "alpha": 0.7}
MARK_STYLE = {"color": "tab:gray", "ls": ":", "lw": 0.8}


def _target(ax, target) -> bool:
    if target is None:
        return False
    if isinstance(target, tuple):
        t, v = (np.asarray(a, dtype=float) for a in target)
        if not t.size:
            return False
        ax.step(t, v, where="post", label="target", **TARGET_STYLE)
    else:
        ax.axhline(float(target), label="target", **TARGET_STYLE)
    return True


def _marks(axes, marks) -> None:
    for t, label in marks:
        for ax in axes:
            ax.axvline(t, **MARK_STYLE)
        axes[0].annotate(label, (t, 1.0), xycoords=("data", "axes fraction"), rotation=90, fontsize=6,
                         va="top", ha="right", color="dimgray")


def plot_flight(columns: dict[str, np.ndarray], path: str | Path, title: str, *,
                marks: list[tuple[float, str]] = (), targets: dict | None = None) -> Path:
    """States and actuators against time in one figure, with optional targets and marks."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    targets = targets or {}
    panels = STATE_PANELS + CONTROL_PANELS
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.6 * len(panels)), sharex=True)
    # A tlog carries the vehicle's clock (simulated time here) as well as the wall-clock stamps.
    t = columns.get("vehicle_time_s", columns["time_s"])
    labelled = False
    for ax, (key, label) in zip(axes, panels):
        ax.plot(t, columns[key], lw=1.2)
        if _target(ax, targets.get(key)) and not labelled:
            ax.legend(fontsize=7, loc="lower right")
            labelled = True
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    _marks(axes, marks)
    axes[-1].set_xlabel("vehicle time since arming (s)" if "vehicle_time_s" in columns else "time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(flights: dict[str, dict[str, np.ndarray]], directory: str | Path, subtitle: str,
                    targets: dict | None = None) -> list[Path]:
    """Like the paper's Fig. 4 (controls and span) and Fig. 5 (states): every controller on one set of axes."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    targets = targets or {}
    out = []
    for name, panels, title in (("controls.png", CONTROL_PANELS, "controls and span"),
                                ("states.png", STATE_PANELS, "states")):
        fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.9 * len(panels)), sharex=True)
        for ax, (key, label) in zip(axes, panels):
            for ctl, cols in flights.items():
                # the ADP rows dash-dotted: seven controllers on one set of axes stay apart
                ax.plot(cols["time_s"], cols[key], lw=1.1, label=ctl, ls="-." if ctl.startswith("adp") else "-")
            _target(ax, targets.get(key))
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=2)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"paper scenario: {title} ({subtitle})")
        fig.tight_layout()
        path = directory / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out


def trim_targets(trim, xi_e: float) -> dict[str, float]:
    """The paper scenario's target lines: the trim state, trim inputs and the game's span xi_e."""
    v, alpha, theta, q, h = trim.state
    elevator, throttle = trim.inputs
    return {"V_m_s": v, "alpha_rad": alpha, "theta_rad": theta, "q_rad_s": q, "alt_m": h,
            "elevator_rad": elevator, "throttle_pct": throttle, "span": xi_e}
