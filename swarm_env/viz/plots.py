"""Static figures: survival curves per mode or method, trajectory plots and comparison bars.

Colours follow the paper: attackers red, defenders cyan, fading to black as Q falls; the HVU is
a gold star. A controller or mode keeps its colour in every figure (:func:`label_colour`: by its
kind, not by its position in a list). Lengths are in the scenario's length unit, times in
seconds. Matplotlib runs on the Agg backend (no display needed).
"""

from __future__ import annotations

import os
import re
import zlib
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..sim.stats import SurvivalCurves
from .render import ATTACKER_RGB, DEFENDER_RGB, fade

__all__ = ["fade", "hvu_loss_text", "label_colour", "plot_comparison", "plot_survival", "plot_trajectories", "plot_trajectory_panels",
           "trajectory_legend"]

LENGTH = "length unit"
# a controller's (or mode's) colour by its kind, first match of the lower-cased label
_KIND_COLOURS = [
    (r"^p0\b", "#1f77b4"), (r"^p1\b", "#ff7f0e"), (r"^p2\b", "#2ca02c"), (r"^p3\b", "#d62728"),
    (r"stationary", "#7f7f7f"), (r"greedy", "#ff7f0e"), (r"screen", "#2ca02c"), (r"random", "#bcbd22"),
    (r"mpc|receding", "#17becf"), (r"plan|track", "#8c564b"),
    (r"(bernstein|optimi[sz]ed).*\bp1\b", "#c5b0d5"), (r"(bernstein|optimi[sz]ed).*\bp3\b", "#6a3d9a"),
    (r"bernstein|optimi[sz]ed|trajectory", "#9467bd"),
    (r"sac", "#f7b6d2"), (r"td3", "#ad494a"), (r"ppo|policy|learn|train", "#e377c2"),
]
_OTHER = ["#1f77b4", "#8c564b", "#17becf", "#bcbd22", "#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173"]
_STYLES = ["-", "--", "-.", ":"]
_MARKERS = ["", "o", "s", "^", "D", "v"]
_HATCHES = ["", "//", "..", "xx", "\\\\"]


def label_colour(label: str) -> str:
    """The colour of a controller or mode label, the same in every figure and run: by its kind
    (``stationary`` grey, ``greedy`` orange, ``screen`` green, Bernstein purples, learned policies
    pink, modes P0-P3 blue / orange / green / red), else fixed by a checksum of the label."""
    low = label.lower()
    for pattern, colour in _KIND_COLOURS:
        if re.search(pattern, low):
            return colour
    return _OTHER[zlib.crc32(label.encode()) % len(_OTHER)]


def hvu_loss_text(one_minus_q0: float) -> str:
    """``"HVU lost with probability 0.175"`` (``1.4e-14`` for tiny ones), for figure titles."""
    v = float(one_minus_q0)
    return f"HVU lost with probability {v:.1e}" if 0 < v < 1e-3 else f"HVU lost with probability {v:.3f}"


def _repeats(labels: Sequence[str]) -> list[int]:
    """For each label, its rank among the labels of its colour, alphabetically (0: the first), so
    that the hatch telling two of a kind apart does not depend on the order of the rows."""
    by_colour: dict[str, list[str]] = {}
    for lb in labels:
        by_colour.setdefault(label_colour(lb), []).append(lb)
    return [sorted(by_colour[label_colour(lb)]).index(lb) for lb in labels]


def plot_survival(curves: Mapping[str, SurvivalCurves], path: str | os.PathLike[str], title: str = "") -> None:
    """One panel each for the HVU, attackers and defenders; one line per label (its colour by
    :func:`label_colour`, its line style and marker by its place, so that coinciding lines stay
    visible) and, for Monte Carlo curves, the shaded 95 % band."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.9), sharey=True)
    banded = False
    n = len(curves)
    for i, (label, c) in enumerate(curves.items()):
        col = label_colour(label)
        style = dict(ls=_STYLES[i % len(_STYLES)], marker=_MARKERS[i % len(_MARKERS)], ms=4.5, mfc="none",
                     lw=1.8 if n == 1 else 2.2 - 0.25 * min(i, 4), alpha=0.95)
        for ax, (m, lo, hi) in zip(axes, [(c.hvu, c.hvu_lo, c.hvu_hi),
                                          (c.attackers, c.attackers_lo, c.attackers_hi),
                                          (c.defenders, c.defenders_lo, c.defenders_hi)]):
            t = np.asarray(c.t)
            step = max(1, len(t) // 8)
            every = ((i * step) // n % step, step)  # markers staggered between the lines
            ax.plot(t, m, color=col, label=label, markevery=every, **style)
            if not np.allclose(lo, hi):
                ax.fill_between(t, lo, hi, color=col, alpha=0.2, lw=0)
                banded = True
    for ax, name in zip(axes, ["HVU survival Q_0", "mean attacker survival", "mean defender survival"]):
        ax.set_title(name)
        ax.set_xlabel("t [s]")
        ax.set_ylim(-0.02, 1.04)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("probability (P0: fraction alive;\nshaded: 95 % band)" if banded else "probability")
    axes[0].legend(loc="lower left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def trajectory_legend() -> list:
    """Legend handles of :func:`plot_trajectories`' marks."""
    from matplotlib.lines import Line2D

    return [
        Line2D([], [], color=ATTACKER_RGB, lw=1.2, label="attacker path"),
        Line2D([], [], color=DEFENDER_RGB, lw=1.6, label="defender path"),
        Line2D([], [], ls="", marker="o", ms=5, mfc="none", mec="0.35", label="start"),
        Line2D([], [], ls="", marker="o", ms=5, color="0.35", label="at t_f (darker: lower Q)"),
        Line2D([], [], ls="", marker="o", ms=5, color="black", label="destroyed (Q = 0)"),
        Line2D([], [], ls="", marker="*", ms=13, mfc="gold", mec="k", label="HVU"),
    ]


def _extent(panels: Sequence[Mapping[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Common x-y limits of the panels' paths and HVUs, with a margin."""
    pts = np.concatenate([np.concatenate([p["attacker_pos"].reshape(-1, 3), p["defender_pos"].reshape(-1, 3),
                                          np.asarray(p["hvu_pos"]).reshape(1, 3)])[:, :2] for p in panels])
    lo, hi = pts.min(0), pts.max(0)
    span = hi - lo
    pad = np.maximum(0.06 * span, 0.02 * float(span.max())) + 0.5
    return lo - pad, hi + pad


def plot_trajectories(
    attacker_pos: np.ndarray,
    defender_pos: np.ndarray,
    attacker_q: np.ndarray,
    defender_q: np.ndarray,
    hvu_pos: np.ndarray,
    ax=None,
    title: str = "",
    path: str | os.PathLike[str] | None = None,
    limits: tuple[np.ndarray, np.ndarray] | None = None,
    legend: bool = True,
) -> None:
    """Top view (x-y) of one engagement's paths, each segment faded by the agent's Q then.

    Args:
        attacker_pos: (T, N, 3); defender_pos: (T, M, 3); attacker_q: (T, N); defender_q: (T, M);
        hvu_pos: (3,).
        limits: ``(lo, hi)`` x-y limits (e.g. shared by several panels); default: the paths'.
        legend: draw the legend of the marks (:func:`trajectory_legend`) in the axes.
    """
    from matplotlib.collections import LineCollection

    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6, 6))
    for pos, q, rgb, lw in ((attacker_pos, attacker_q, ATTACKER_RGB, 0.7), (defender_pos, defender_q, DEFENDER_RGB, 1.4)):
        if pos.shape[1] == 0:
            continue
        seg = np.stack([pos[:-1, :, :2], pos[1:, :, :2]], axis=2)  # (T-1, K, 2, 2)
        seg = seg.transpose(1, 0, 2, 3).reshape(-1, 2, 2)
        cols = fade(rgb, q[1:].T.reshape(-1))
        ax.add_collection(LineCollection(seg, colors=cols, linewidths=lw))
        ax.scatter(pos[-1, :, 0], pos[-1, :, 1], s=12, c=fade(rgb, q[-1]), zorder=3)
        ax.scatter(pos[0, :, 0], pos[0, :, 1], s=8, facecolors="none", edgecolors=rgb, lw=0.6, zorder=3)
    ax.scatter([hvu_pos[0]], [hvu_pos[1]], marker="*", s=220, c="gold", edgecolors="k", zorder=4)
    lo, hi = limits if limits is not None else _extent([dict(attacker_pos=attacker_pos, defender_pos=defender_pos,
                                                              hvu_pos=hvu_pos)])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"x ({LENGTH})")
    ax.set_ylabel(f"y ({LENGTH})")
    ax.set_title(title or "top view of the paths", fontsize=10)
    if legend:
        ax.legend(handles=trajectory_legend(), fontsize=7, loc="best", framealpha=0.85)
    if own:
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=120)
        plt.close(fig)


def plot_trajectory_panels(panels: Sequence[tuple[str, Mapping[str, np.ndarray]]], path: str | os.PathLike[str],
                           title: str = "", width: float = 11.0) -> None:
    """Top views of several engagements on one x-y range and scale (equal aspect), side by side
    when the paths are about as tall as wide, stacked when they are wide, the figure sized to the
    data so that no half of it is empty; one legend for all.

    Args:
        panels: ``(title, positions)``, positions as :func:`train.evaluation.evaluate_controller`'s
            ``positions`` (``attacker_pos``, ``defender_pos``, ``attacker_q``, ``defender_q``, ``hvu_pos``).
    """
    lo, hi = _extent([p for _, p in panels])
    w, h = hi - lo
    n = len(panels)
    stacked = n > 1 and w / h > 1.6
    rows, cols = (n, 1) if stacked else (1, n)
    pw = width / cols - 0.9  # the axes' width: the y labels take the rest
    ph = min(max(pw * h / w, 1.6), 7.0)
    ncol = 6 if width >= 10 else 3
    legend_h = 0.35 * (6 // ncol)
    fig_h = rows * (ph + 0.75) + 0.6 + legend_h
    fig, axes = plt.subplots(rows, cols, figsize=(width, fig_h), squeeze=False)
    for ax, (name, p) in zip(axes.ravel(), panels):
        plot_trajectories(p["attacker_pos"], p["defender_pos"], p["attacker_q"], p["defender_q"], p["hvu_pos"],
                          ax=ax, title=name, limits=(lo, hi), legend=False)
    fig.legend(handles=trajectory_legend(), loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, (legend_h + 0.1) / fig_h, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_comparison(rows: list[dict], path: str | os.PathLike[str], title: str = "") -> None:
    """Bars of the mean HVU survival, attackers destroyed and defenders lost per controller, with
    their 95 % intervals as whiskers (HVU: Wilson; the counts: normal approximation); each
    controller's colour by its kind (:func:`label_colour`), hatched where two share one.

    Args:
        rows: dicts with ``label`` and ``hvu_survival`` / ``attackers_destroyed`` /
            ``defenders_lost`` each ``{"mean", "lo", "hi"}`` (as :func:`train.evaluation.summary`),
            optionally ``n_attackers`` / ``n_defenders``.
    """
    labels = [r["label"] for r in rows]
    colours = [label_colour(lb) for lb in labels]
    hatches = [_HATCHES[k % len(_HATCHES)] for k in _repeats(labels)]
    fig, axes = plt.subplots(1, 3, figsize=(4.2 * 3, 0.45 * len(rows) + 2.6))
    y = np.arange(len(rows))
    n_att = rows[0].get("n_attackers") if rows else None
    n_def = rows[0].get("n_defenders") if rows else None
    names = ("HVU survival at t_f", "attackers destroyed", "defenders lost")
    xlabels = ("fraction of runs the HVU survives", f"mean number{f' (of {n_att})' if n_att else ''}",
               f"mean number{f' (of {n_def})' if n_def else ''}")
    for ax, key, name, xlabel in zip(axes, ("hvu_survival", "attackers_destroyed", "defenders_lost"), names, xlabels):
        m = np.array([r[key]["mean"] for r in rows])
        lo = np.array([r[key]["lo"] for r in rows])
        hi = np.array([r[key]["hi"] for r in rows])
        bars = ax.barh(y, m, xerr=np.clip(np.stack([m - lo, hi - m]), 0.0, None), color=colours, capsize=3, alpha=0.85,
                       edgecolor="0.25", lw=0.6)
        for bar, hatch in zip(bars, hatches):
            bar.set_hatch(hatch)
        top = float(np.max(hi)) if len(hi) else 1.0
        for yi, (mi, hii) in enumerate(zip(m, hi)):
            ax.text(hii + 0.015 * (top or 1.0), yi, f"{mi:.3g}" if key != "hvu_survival" else f"{mi:.3f}",
                    va="center", fontsize=7, color="0.2")
        ax.set_yticks(y, labels if ax is axes[0] else [""] * len(rows))
        ax.invert_yaxis()
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
        ax.set_xlim(0, 1.12 if key == "hvu_survival" else 1.15 * (top or 1.0))
    fig.text(0.5, 0.01, "bars: means; whiskers: 95 % intervals (HVU survival: Wilson; counts: normal approximation)",
             ha="center", fontsize=8, color="0.3")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
