"""Figures of flights (states, controls, span) and of model fits, fit for a paper, with matplotlib's file backend.

What makes them publishable:

- **Formats.** A figure is written in the format its file's suffix names:
  ``.png`` at 300 dpi, ``.pdf`` or ``.svg`` as vectors; ``formats`` writes
  the same figure in more of them beside it (:data:`FORMATS`).
- **Colours and lines.** Okabe and Ito's colour-blind-safe palette, and every
  series of a comparison has its own line style and marker too, so two
  controllers whose values coincide (lqr_span_input and lqr_learned fly the
  same J) are both visible, and a greyscale print tells them apart.
- **Symbols and units.** Axis labels name the quantity, its symbol (ξ, α, θ,
  δ_e, δ_t) and its SI unit; the x axis names its clock (the truth log's,
  or the vehicle's for telemetry).
- **No run details in titles.** The setup a figure shows (through what link,
  which noise) goes into the file's metadata, not onto the figure, where a
  paper puts its own caption.

Targets are drawn dashed: a number is a constant (the paper scenario's trim),
a pair of arrays (times, values) a step that holds each value from its time
on (a mission's targets). Marks are dotted vertical lines with a label, e.g.
where mission items were reached; labels are staggered so that close ones do
not overlap.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")  # files only; no display on SITL machines
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.rcsetup import cycler  # noqa: E402  (matplotlib.cycler, which its stubs do not name)

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType

FORMATS = ("png", "pdf", "svg")
PNG_DPI = 300
# Okabe & Ito (2008), "Color Universal Design": told apart with every common colour-vision deficiency.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#F0E442")
LINE_STYLES = ("-", "--", "-.", ":", (0, (5, 1.5)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 1)), (0, (8, 2, 2, 2)))
MARKERS = ("o", "s", "^", "v", "D", "X", "P", "*")
STATE_PANELS = (
    ("V_m_s", "airspeed\n$V$ (m/s)"),
    ("alpha_rad", "angle of attack\n$\\alpha$ (rad)"),
    ("theta_rad", "pitch\n$\\theta$ (rad)"),
    ("q_rad_s", "pitch rate\n$q$ (rad/s)"),
    ("alt_m", "altitude\n$h$ (m)"),
)
CONTROL_PANELS = (
    ("elevator_rad", "elevator\n$\\delta_e$ (rad)"),
    ("throttle_pct", "throttle\n$\\delta_t$ (%)"),
    ("span", "span ratio\n$\\xi$ (–)"),
)
TARGET_STYLE = {"color": "black", "ls": "--", "lw": 0.9, "alpha": 0.7}
MARK_STYLE = {"color": "0.45", "ls": ":", "lw": 0.8}
TRUTH_CLOCK = "truth time (s)"  # the plant's simulated time: the truth log's time_s
VEHICLE_CLOCK = "vehicle time since arming (s)"  # the vehicle's time_boot_ms, from its first arming
STYLE: dict[RcKeyType, object] = {
    "font.size": 8,
    "axes.labelsize": 8,
    "legend.fontsize": 7,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "axes.prop_cycle": cycler(color=PALETTE),
    "savefig.bbox": "tight",
    "pdf.fonttype": 42,
    "svg.fonttype": "none",
}


@dataclass(frozen=True)
class FlightSeries:
    """Each quantity as (times, values) on one clock (``clock``: the x axis label, e.g. the truth log's).

    A truth log's columns share one time base; telemetry keeps each stream at its own samples."""

    series: dict[str, tuple[np.ndarray, np.ndarray]]
    clock: str = TRUTH_CLOCK

    @classmethod
    def from_columns(cls, columns: dict[str, np.ndarray], clock: str = TRUTH_CLOCK) -> FlightSeries:
        """Truth-log shaped columns (``time_s`` and one array per quantity); a ``vehicle_time_s`` column
        (telemetry on the ATTITUDE base) is taken as the time base instead."""
        if "vehicle_time_s" in columns:
            t, clock = np.asarray(columns["vehicle_time_s"], float), VEHICLE_CLOCK
        else:
            t = np.asarray(columns["time_s"], float)
        return cls(
            {k: (t, np.asarray(v, float)) for k, v in columns.items() if k not in ("time_s", "vehicle_time_s")}, clock
        )


def figure_paths(path: str | Path, formats=()) -> list[Path]:
    """``path`` and the same name in each of ``formats`` (its suffix's format first, each once)."""
    path = Path(path)
    out = [path]
    for fmt in formats:
        other = path.with_suffix(f".{fmt}")
        if other not in out:
            out.append(other)
    return out


def save_figure(fig, path: str | Path, formats=(), metadata: dict | None = None) -> list[Path]:
    """Write ``fig`` to ``path`` (format from its suffix: png at 300 dpi, pdf, svg) and in ``formats``."""
    paths = figure_paths(path, formats)
    for p in paths:
        fmt = p.suffix.lstrip(".").lower()
        if fmt not in FORMATS:
            raise ValueError(f"{p}: a figure is .png, .pdf or .svg")
        p.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(p, format=fmt, dpi=PNG_DPI, metadata=_metadata(fmt, metadata or {}))
    plt.close(fig)
    return paths


def _metadata(fmt: str, meta: dict) -> dict:
    """The figure's title and description under the keys each backend knows."""
    title, text = meta.get("title", ""), meta.get("description", "")
    return {"Title": title, "Subject" if fmt == "pdf" else "Description": text}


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
    """Dotted lines on every panel; the labels above the top one, in three staggered rows (close marks do
    not overlap, and no label covers data)."""
    for k, (t, label) in enumerate(sorted(marks)):
        for ax in axes:
            ax.axvline(t, **MARK_STYLE)
        axes[0].annotate(
            label,
            (t, 1.03 + 0.14 * (k % 3)),
            xycoords=("data", "axes fraction"),
            fontsize=6,
            va="bottom",
            ha="center",
            color="0.3",
            annotation_clip=False,
        )


def plot_flight(
    flight,
    path: str | Path,
    title: str | None = None,
    *,
    marks: Sequence[tuple[float, str]] = (),
    targets: dict | None = None,
    formats=(),
) -> Path:
    """States and actuators against time in one figure, with optional targets and marks.

    ``flight``: a :class:`FlightSeries`, or truth-log shaped columns. Returns ``path`` (``formats``: also
    written beside it)."""
    series = flight if isinstance(flight, FlightSeries) else FlightSeries.from_columns(flight)
    targets = targets or {}
    panels = STATE_PANELS + CONTROL_PANELS
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(len(panels), 1, figsize=(6.5, 1.25 * len(panels)), sharex=True)
        labelled = False
        for ax, (key, label) in zip(axes, panels):
            t, v = series.series.get(key, (np.zeros(0), np.zeros(0)))
            ax.plot(t, v, lw=1.0, color=PALETTE[0], label="flown")
            if _target(ax, targets.get(key)) and not labelled:
                ax.legend(loc="lower right")
                labelled = True
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        _marks(axes, marks)
        axes[-1].set_xlabel(series.clock)
        fig.align_ylabels(axes)
        save_figure(fig, path, formats, {"title": title or "flight", "description": series.clock})
    return Path(path)


def plot_comparison(
    flights: dict[str, dict[str, np.ndarray]],
    directory: str | Path,
    subtitle: str,
    targets: dict | None = None,
    formats=("png", "pdf"),
) -> list[Path]:
    """Like the paper's Fig. 4 (controls and span) and Fig. 5 (states): every controller on one set of axes.

    Each controller has a colour, a line style and a marker of its own (markers spaced and offset per
    controller), so coinciding lines stay visible. ``subtitle`` (the setup) goes into the files' metadata.
    Writes controls.* and states.* in ``formats`` (by default a 300 dpi PNG to look at and a PDF to print)."""
    directory = Path(directory)
    targets = targets or {}
    out = []
    for name, panels, what in (("controls", CONTROL_PANELS, "controls and span"), ("states", STATE_PANELS, "states")):
        with plt.rc_context(STYLE):
            fig, axes = plt.subplots(len(panels), 1, figsize=(6.5, 1.5 * len(panels)), sharex=True)
            for ax, (key, label) in zip(axes, panels):
                for k, (ctl, cols) in enumerate(flights.items()):
                    t = np.asarray(cols["time_s"], float)
                    every = max(1, len(t) // 12)
                    ax.plot(
                        t,
                        cols[key],
                        lw=1.0,
                        label=ctl,
                        color=PALETTE[k % len(PALETTE)],
                        ls=LINE_STYLES[k % len(LINE_STYLES)],
                        marker=MARKERS[k % len(MARKERS)],
                        ms=3.5,
                        markevery=(k * every // max(1, len(flights)), every),
                        fillstyle="none",
                    )
                _target(ax, targets.get(key))
                ax.set_ylabel(label)
                ax.grid(alpha=0.3)
            axes[0].legend(ncol=min(4, len(flights) + 1), loc="lower left", bbox_to_anchor=(0.0, 1.02), frameon=False)
            axes[-1].set_xlabel(TRUTH_CLOCK)
            fig.align_ylabels(axes)
            out += save_figure(
                fig,
                directory / f"{name}.{formats[0]}",
                formats[1:],
                {"title": f"paper scenario: {what}", "description": subtitle},
            )
    return out


def plot_fit(panels: list[dict], path: str | Path, formats=()) -> Path:
    """Measured y against the model's prediction, per component and span (like the paper's Fig. 3).

    ``panels``: one dict per span with ``xi``, ``t_s`` (the flight's time, s), ``measured`` and
    ``predicted`` (n x 5: the learned dynamics' rows V', alpha', theta', q', h' in SI units)."""
    rows = (
        (r"$\dot V$ (m/s$^2$)"),
        (r"$\dot\alpha$ (rad/s)"),
        (r"$\dot\theta$ (rad/s)"),
        (r"$\dot q$ (rad/s$^2$)"),
        (r"$\dot h$ (m/s)"),
    )
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(len(rows), len(panels), figsize=(2.4 * len(panels), 7.5), squeeze=False, sharex="col")
        for j, d in enumerate(panels):
            for i, row in enumerate(rows):
                ax = axes[i][j]
                ax.plot(d["t_s"], d["measured"][:, i], lw=0.8, color=PALETTE[0], label="measured $y$")
                ax.plot(
                    d["t_s"],
                    d["predicted"][:, i],
                    lw=0.8,
                    color=PALETTE[1],
                    ls="--",
                    label=r"model $\Phi(x)\,a(\xi)$, adapted",
                )
                ax.grid(alpha=0.3)
                if j == 0:
                    ax.set_ylabel(f"$y_{i + 1}$: {row}")
                if i == 0:
                    ax.set_title(rf"$\xi$ = {d['xi']:g}")
            axes[-1][j].set_xlabel("flight time (s)")
        axes[0][0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.25), ncol=2, frameon=False)
        fig.suptitle("learned drift on held-out flights: measured against predicted", y=1.04)
        save_figure(fig, path, formats, {"title": "model fit", "description": "held-out flights, later window"})
    return Path(path)


def trim_targets(trim, xi_e: float) -> dict[str, float]:
    """The paper scenario's target lines: the trim state, trim inputs and the game's span xi_e."""
    v, alpha, theta, q, h = trim.state
    elevator, throttle = trim.inputs
    return {
        "V_m_s": v,
        "alpha_rad": alpha,
        "theta_rad": theta,
        "q_rad_s": q,
        "alt_m": h,
        "elevator_rad": elevator,
        "throttle_pct": throttle,
        "span": xi_e,
    }
