"""Learning curves of ``swarm train`` run folders: P0 survival of the periodic evaluations.

``python -m train.curves RUN [RUN ...] --out runs/curves.png``
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["learning_curves_figure"]


def learning_curves_figure(runs: list[str | Path], out: str | Path) -> Path:
    """P0 survival of the periodic evaluations of ``swarm train`` runs (APG or SB3) against training
    wall time and against simulated engagement-seconds (the run folders' ``eval_history.json``).

    ``python -m train.curves RUN [RUN ...] --out runs/curves.png``
    """
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for run in map(Path, runs):
        hist = json.loads((run / "eval_history.json").read_text())
        name = json.loads((run / "results.json").read_text()).get("name", run.name) if (run / "results.json").exists() else run.name
        y = [h["hvu_survival"]["mean"] for h in hist]
        lo = [h["hvu_survival"]["lo"] for h in hist]
        hi = [h["hvu_survival"]["hi"] for h in hist]
        for ax, key, scale in ((axes[0], "train_wall_s", 60.0), (axes[1], "engagement_seconds", 3600.0)):
            x = [h.get(key, float("nan")) / scale for h in hist]
            ax.plot(x, y, "o-", label=name)
            ax.fill_between(x, lo, hi, alpha=0.15)
    axes[0].set_xlabel("training wall time (min)")
    axes[1].set_xlabel("simulated engagement time (h)")
    axes[1].set_xscale("log")
    axes[0].set_ylabel("P0 HVU survival (95 % interval)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="learning curves of swarm train run folders (P0 survival)")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", default="runs/curves.png")
    a = ap.parse_args()
    print(learning_curves_figure(a.runs, a.out))
