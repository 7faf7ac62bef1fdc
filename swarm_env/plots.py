"""Static figures: survival curves per mode or method, and trajectory plots.

Colours follow the paper: attackers red, defenders cyan, fading to black as Q falls; the HVU is
a gold star. Matplotlib runs on the Agg backend (no display needed).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .render import ATTACKER_RGB, DEFENDER_RGB, fade
from .stats import SurvivalCurves

__all__ = ["fade", "plot_comparison", "plot_survival", "plot_trajectories"]


def plot_survival(curves: Mapping[str, SurvivalCurves], path: str | os.PathLike[str], title: str = "") -> None:
    """One panel each for the HVU, attackers and defenders; one line (and band) per label."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, c) in enumerate(curves.items()):
        col = colours[i % len(colours)]
        for ax, (m, lo, hi) in zip(axes, [(c.hvu, c.hvu_lo, c.hvu_hi),
                                          (c.attackers, c.attackers_lo, c.attackers_hi),
                                          (c.defenders, c.defenders_lo, c.defenders_hi)]):
            ax.plot(c.t, m, color=col, label=label, lw=1.8)
            if not np.allclose(lo, hi):
                ax.fill_between(c.t, lo, hi, color=col, alpha=0.25, lw=0)
    for ax, name in zip(axes, ["HVU survival Q_0", "mean attacker survival", "mean defender survival"]):
        ax.set_title(name)
        ax.set_xlabel("t [s]")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("probability (P0: fraction alive, 95 % band)")
    axes[0].legend(loc="lower left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_trajectories(
    attacker_pos: np.ndarray,
    defender_pos: np.ndarray,
    attacker_q: np.ndarray,
    defender_q: np.ndarray,
    hvu_pos: np.ndarray,
    ax=None,
    title: str = "",
    path: str | os.PathLike[str] | None = None,
) -> None:
    """Top view (x-y) of one engagement's paths, each segment faded by the agent's Q then.

    Args:
        attacker_pos: (T, N, 3); defender_pos: (T, M, 3); attacker_q: (T, N); defender_q: (T, M);
        hvu_pos: (3,).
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
    ax.scatter([hvu_pos[0]], [hvu_pos[1]], marker="*", s=220, c="gold", edgecolors="k", zorder=4, label="HVU")
    allp = np.concatenate([attacker_pos.reshape(-1, 3), defender_pos.reshape(-1, 3)])[:, :2]
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.05 * float((hi - lo).max()) + 1
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title or "trajectories (attackers red, defenders cyan; darker = lower Q)")
    if own:
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=120)
        plt.close(fig)


def plot_comparison(rows: list[dict], path: str | os.PathLike[str], title: str = "") -> None:
    """Bars with 95 % intervals of HVU survival, attackers destroyed and defenders lost per controller.

    Args:
        rows: dicts with ``label`` and ``hvu_survival`` / ``attackers_destroyed`` /
            ``defenders_lost`` each ``{"mean", "lo", "hi"}`` (as :func:`train.evaluation.summary`).
    """
    labels = [r["label"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(4.2 * 3, 0.45 * len(rows) + 2.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    y = np.arange(len(rows))
    for ax, key, name in zip(axes, ("hvu_survival", "attackers_destroyed", "defenders_lost"),
                             ("HVU survival at t_f", "attackers destroyed", "defenders lost")):
        m = np.array([r[key]["mean"] for r in rows])
        lo = np.array([r[key]["lo"] for r in rows])
        hi = np.array([r[key]["hi"] for r in rows])
        ax.barh(y, m, xerr=np.clip(np.stack([m - lo, hi - m]), 0.0, None), color=[colours[i % len(colours)] for i in range(len(rows))],
                capsize=3, alpha=0.85)
        ax.set_yticks(y, labels if ax is axes[0] else [""] * len(rows))
        ax.invert_yaxis()
        ax.set_title(name)
        ax.grid(axis="x", alpha=0.3)
        if key == "hvu_survival":
            ax.set_xlim(0, 1.0)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
