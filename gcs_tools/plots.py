"""PNG plots of flights (states, controls, span) with matplotlib's file-only backend."""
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


def plot_flight(columns: dict[str, np.ndarray], path: str | Path, title: str) -> Path:
    """States and actuators against time in one figure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    panels = STATE_PANELS + CONTROL_PANELS
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.6 * len(panels)), sharex=True)
    # A tlog carries the vehicle's clock (simulated time here) as well as the wall-clock stamps.
    t = columns.get("vehicle_time_s", columns["time_s"])
    for ax, (key, label) in zip(axes, panels):
        ax.plot(t, columns[key], lw=1.2)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("vehicle time (s)" if "vehicle_time_s" in columns else "time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_comparison(flights: dict[str, dict[str, np.ndarray]], directory: str | Path, subtitle: str) -> list[Path]:
    """Like the paper's Fig. 4 (controls and span) and Fig. 5 (states): every controller on one set of axes."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, panels, title in (("controls.png", CONTROL_PANELS, "controls and span"),
                                ("states.png", STATE_PANELS, "states")):
        fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.9 * len(panels)), sharex=True)
        for ax, (key, label) in zip(axes, panels):
            for ctl, cols in flights.items():
                # the ADP rows dash-dotted: seven controllers on one set of axes stay apart
                ax.plot(cols["time_s"], cols[key], lw=1.1, label=ctl, ls="-." if ctl.startswith("adp") else "-")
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
