"""The campaign's figures (matplotlib, file-only backend): J per class as box plots, the paired win-rate
matrix per class, and the trajectories of one cell's pairing.

Colours are the Okabe-Ito palette (distinguishable with every common colour-vision deficiency), each
controller also has its own marker and line style, so a grey-scale print still tells them apart. 300 dpi
PNG, and PDF/SVG on request.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")
LINES = ("-", "--", "-.", ":")
DPI = 300
FORMATS = ("png", "pdf", "svg")


def style(i: int) -> dict:
    return {"color": OKABE_ITO[i % len(OKABE_ITO)], "marker": MARKERS[i % len(MARKERS)], "ls": LINES[i % len(LINES)]}


def _save(fig, path: Path, formats) -> list[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for f in formats:
        p = path.with_suffix(f".{f}")
        fig.savefig(p, dpi=DPI, bbox_inches="tight")
        out.append(p)
    plt.close(fig)
    return out


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return math.ceil(n / cols), cols


def box_plots(rows: list[dict], analysis: dict, controllers: list[str], path: Path, formats=("png",)) -> list[Path]:
    """One panel per class: J of every controller (finite J only, log scale), failure rate written below."""
    classes = list(analysis["classes"])
    nr, nc = _grid(len(classes))
    fig, axes = plt.subplots(nr, nc, figsize=(4.2 * nc, 3.4 * nr), squeeze=False)
    for ax, k in zip(axes.flat, classes):
        ctl = [c for c in controllers if c in analysis["classes"][k]["controllers"]]
        data = [
            np.array(
                [
                    r["J"]
                    for r in rows
                    if r["class"] == k and r["controller"] == c and not r["failed"] and math.isfinite(r["J"])
                ]
            )
            for c in ctl
        ]
        keep = [i for i, d in enumerate(data) if d.size]
        if keep:
            bp = ax.boxplot(
                [data[i] for i in keep],
                positions=keep,
                widths=0.6,
                patch_artist=True,
                showfliers=True,
                medianprops={"color": "black"},
            )
            for j, i in enumerate(keep):
                st = style(controllers.index(ctl[i]))
                bp["boxes"][j].set(facecolor=st["color"], alpha=0.55, hatch=("//" if i % 2 else None))
                bp["fliers"][j].set(marker=st["marker"], markersize=3, markeredgecolor=st["color"])
        if any(d.size and (d > 0).all() for d in data):
            ax.set_yscale("log")
        fails = [analysis["classes"][k]["controllers"][c]["failure_rate"] for c in ctl]
        ax.set_xticks(range(len(ctl)))
        ax.set_xticklabels(
            [f"{c}\nfail {100 * f:.0f} %" for c, f in zip(ctl, fails)], rotation=60, ha="right", fontsize=6
        )
        ax.set_title(k, fontsize=9)
        ax.set_ylabel("J (paper's cost, weighted s)", fontsize=7)
        ax.tick_params(axis="y", which="both", labelsize=7)
        ax.grid(axis="y", lw=0.3, alpha=0.6)
    for ax in list(axes.flat)[len(classes) :]:
        ax.set_visible(False)
    fig.suptitle("J per class and controller (failed cells left out; their share under each box)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, formats)


def win_matrix(analysis: dict, path: Path, formats=("png",)) -> list[Path]:
    """One matrix per class: the paired win rate of the row's controller against the column's."""
    classes = list(analysis["classes"])
    nr, nc = _grid(len(classes))
    fig, axes = plt.subplots(nr, nc, figsize=(4.4 * nc, 4.0 * nr), squeeze=False)
    image = None
    for ax, k in zip(axes.flat, classes):
        c = analysis["classes"][k]
        ctl = c["ranking"]
        m = np.full((len(ctl), len(ctl)), np.nan)
        for i, a in enumerate(ctl):
            for j, b in enumerate(ctl):
                if a != b and c["win_rate"][a][b]["pairs"]:
                    m[i, j] = c["win_rate"][a][b]["rate"]
        image = ax.imshow(m, vmin=0.0, vmax=1.0, cmap="cividis")
        for i in range(len(ctl)):
            for j in range(len(ctl)):
                if np.isfinite(m[i, j]):
                    ax.text(
                        j,
                        i,
                        f"{100 * m[i, j]:.0f}",
                        ha="center",
                        va="center",
                        fontsize=5,
                        color="white" if m[i, j] < 0.55 else "black",
                    )
        ax.set_xticks(range(len(ctl)))
        ax.set_yticks(range(len(ctl)))
        ax.set_xticklabels(ctl, rotation=60, ha="right", fontsize=6)
        ax.set_yticklabels(ctl, fontsize=6)
        ax.set_title(f"{k}: row beats column (%)", fontsize=8)
    for ax in list(axes.flat)[len(classes) :]:
        ax.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.6, label="paired win rate (-)")
    return _save(fig, path, formats)


PANELS = (
    ("V_m_s", "airspeed V (m/s)"),
    ("alt_m", "altitude h (m)"),
    ("alpha_rad", "angle of attack α (rad)"),
    ("q_rad_s", "pitch rate q (rad/s)"),
    ("elevator_rad", "elevator δe (rad)"),
    ("throttle_pct", "throttle δt (%)"),
    ("span", "span ratio ξ (-)"),
)


def trajectories(flights: dict[str, Mapping], path: Path, title: str, formats=("png",)) -> list[Path]:
    """The truth-log columns of each controller's flight of one pairing (same scenario, seed, airframe)."""
    panels = [(k, label) for k, label in PANELS if any(k in cols for cols in flights.values())]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.5, 1.5 * len(panels)), sharex=True, squeeze=False)
    names = list(flights)
    for i, name in enumerate(names):
        cols = flights[name]
        st = style(i)
        t = np.asarray(cols["time_s"], dtype=float)
        every = max(1, t.size // 12)
        for ax, (key, _) in zip(axes[:, 0], panels):
            if key in cols:
                ax.plot(
                    t,
                    cols[key],
                    color=st["color"],
                    ls=st["ls"],
                    lw=1.0,
                    marker=st["marker"],
                    markevery=every,
                    markersize=3,
                    label=name,
                )
    for ax, (_, label) in zip(axes[:, 0], panels):
        ax.set_ylabel(label, fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(lw=0.3, alpha=0.6)
    axes[-1, 0].set_xlabel("time t (s)", fontsize=8)
    axes[0, 0].legend(fontsize=6, ncol=min(4, len(names)), loc="best")
    axes[0, 0].set_title(title, fontsize=8)
    fig.tight_layout()
    return _save(fig, path, formats)
