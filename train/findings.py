"""The plan-strength sweep of finding (b): how each model's verdict moves as a plan weakens.

A plan's strength is varied by blending its control points with the stationary plan's,
C(a) = C_stat + a (C_opt - C_stat), a in [0, 1] (a = 1: the optimised plan, a = 0: the
defenders stay put; C_0 is the same in both, so every blend starts where the defenders are, and
the acceleration control points are blended too, so every blend satisfies the bound). Each blend
is fed to all four models on the same layout: P0 with its Wilson interval over ``runs``
realisations, P1, P2 and P3 deterministically (in ``dtype``, float64 by default). Besides HVU
survival at t_f, each row gives the time at which the HVU is lost: the first time P0's fraction
alive, or the model's Q_0, falls below one half (None when it never does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from swarm_env import Scenario

__all__ = ["fly_p0", "paired_markdown", "paired_summary", "plan_strength_markdown", "plan_strength_sweep",
           "plot_plan_strength"]

MODES = ("P0", "P1", "P2", "P3")
# overlapping curves stay distinguishable: colour, line style and marker per model
_STYLES = {"P0": dict(color="k", lw=2.0, marker="o", ms=4), "P1": dict(color="tab:red", ls="--", marker="s", ms=4),
           "P2": dict(color="tab:blue", ls="-.", marker="^", ms=4), "P3": dict(color="tab:green", ls=":", marker="D", ms=4)}


def _half_time(t: np.ndarray, q: np.ndarray) -> float | None:
    below = np.flatnonzero(np.asarray(q) < 0.5)
    return float(t[below[0]]) if below.size else None


def plan_strength_sweep(trajectory, scenario: Scenario, alphas: list[float], runs: int = 200, seed: int = 0,
                        layout_seed: int = 0, dtype: torch.dtype = torch.float64) -> list[dict[str, Any]]:
    """One row per blend a: HVU survival at t_f and the half-survival time in P0, P1, P2 and P3."""
    from agents.bernstein import BernsteinTrajectory
    from agents.trajectory import TrajectoryController

    from .evaluation import evaluate_controller

    c = trajectory.control_points.double()
    stat = c[:, :1].expand_as(c)
    rows = []
    for a in alphas:
        blend = BernsteinTrajectory(stat + float(a) * (c - stat), trajectory.t_final, dict(trajectory.meta, blend=a))
        row: dict[str, Any] = dict(alpha=float(a), max_abs_accel_control_point=blend.max_abs_accel_cp())
        for m in MODES:
            r = evaluate_controller(TrajectoryController(blend), scenario, m, runs if m == "P0" else 1, seed,
                                    layout_seed, dtype=dtype)
            cur = r["curves"]
            row[m] = dict(hvu_survival=r["hvu_survival"], half_time=_half_time(cur.t, cur.hvu),
                          attackers_destroyed=r["attackers_destroyed"]["mean"])
        rows.append(row)
    return rows


def plan_strength_markdown(rows: list[dict[str, Any]], runs: int) -> str:
    head = ("| a | P0 HVU survival (95 % CI) | P1 | P2 | P3 | HVU lost at (s): P0 / P1 / P2 / P3 |\n"
            "|---|---|---|---|---|---|\n")

    def ht(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    body = ""
    for r in rows:
        h = r["P0"]["hvu_survival"]
        body += (f"| {r['alpha']:.2f} | {h['mean']:.3f} [{h['lo']:.3f}, {h['hi']:.3f}] | "
                 + " | ".join(f"{r[m]['hvu_survival']['mean']:.3f}" for m in ("P1", "P2", "P3"))
                 + " | " + " / ".join(ht(r[m]["half_time"]) for m in MODES) + " |\n")
    return (f"HVU survival at t_f of the blends C_stat + a (C_opt - C_stat) in each model (P0: {runs} runs, the "
            "same draws for every a; P1-P3 in float64). 'HVU lost at' is the first time the P0 fraction alive or "
            "the model's Q_0 falls below 0.5 ('-': never).\n\n" + head + body)


def plot_plan_strength(rows: list[dict[str, Any]], path: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = np.array([r["alpha"] for r in rows])
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.5, 4.2))
    for m in MODES:
        st = _STYLES[m]
        y = np.array([r[m]["hvu_survival"]["mean"] for r in rows])
        if m == "P0":
            lo = np.array([r[m]["hvu_survival"]["lo"] for r in rows])
            hi = np.array([r[m]["hvu_survival"]["hi"] for r in rows])
            ax.fill_between(a, lo, hi, color=st.get("color", "k"), alpha=0.2, label="P0 95 % interval")
        ax.plot(a, y, label=m, **st)
        ht = [r[m]["half_time"] for r in rows]
        bx.plot(a, [np.nan if v is None else v for v in ht], label=m, **st)
    ax.set_xlabel("plan strength a  (C = C_stat + a (C_opt - C_stat))")
    ax.set_ylabel("HVU survival at t_f")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    bx.set_xlabel("plan strength a")
    bx.set_ylabel("time the HVU is lost (s): survival < 0.5")
    bx.grid(alpha=0.3)
    bx.legend(loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- plans flown in P0 on common draws: paired comparisons (issue 26) ----------------------------
def fly_p0(trajectory, scenario: Scenario, runs: int, seed: int, layout_seed: int = 0,
           attacker_layouts: list[int] | None = None, dtype: torch.dtype = torch.float32,
           positions: tuple[torch.Tensor, torch.Tensor] | None = None) -> np.ndarray:
    """(L * runs,) bool: the HVU alive at t_f in each P0 realisation of an open-loop plan.

    Realisation ``l * runs + r`` starts from attacker layout l (``attacker_layouts``, default the
    one layout of ``layout_seed``) against ``layout_seed``'s defenders, and its draws are keyed by
    ``(seed, l * runs + r)``: two plans flown with the same arguments see the same draws (common
    random numbers), so their difference is paired. ``positions`` (attackers (N, 3), defenders
    (M, 3)): one given initial state instead of the seeded layouts (a task draw's,
    :meth:`~swarm_env.sim.tasks.TaskDraw.layout`).
    """
    from swarm_env import Simulator, layout_set

    sc = scenario.replace(mode="P0")
    if positions is not None:
        if attacker_layouts is not None:
            raise ValueError("fly_p0: give positions or attacker_layouts, not both")
        layouts = [None]
        att, dfd = positions[0].to(dtype).expand(runs, -1, -1), positions[1].to(dtype)
        where = "the task draw's defenders: fly it on the draw it was made for"
    else:
        layouts = [layout_seed] if attacker_layouts is None else list(attacker_layouts)
        att, dfd = layout_set(sc, layout_seed, layouts, runs, dtype=dtype)
        where = f"layout {layout_seed}'s defenders: fly it on its own layout seed"
    if not np.allclose(trajectory.initial_position.numpy(), dfd.double().numpy(), atol=1e-6):
        raise ValueError(f"the plan starts elsewhere than {where}")
    sim = Simulator(sc, batch_size=len(layouts) * runs, seed=seed, dtype=dtype)
    sim.reset(attacker_pos=att, defender_pos=dfd)
    grid = trajectory.on_grid(sc.dt, sc.n_steps).to(dtype)
    with torch.no_grad():
        h = sim.rollout(defender_pos=grid)
    return h.final.hvu_alive.cpu().numpy().astype(bool)


def paired_summary(outcomes: dict[str, np.ndarray], clusters: int = 1, z: float = 1.959964) -> dict[str, Any]:
    """Survival of each plan (Wilson 95 %) and every pairwise difference (row minus column) with a
    normal 95 % interval of the paired mean difference; with ``clusters`` L > 1 (L layouts of
    equal size) the standard error is that of the L per-layout mean differences (the draws of one
    layout are not independent of its layout)."""
    from swarm_env.sim.stats import wilson_interval

    names = list(outcomes)
    out: dict[str, Any] = dict(plans={}, differences={})
    for n in names:
        a = outcomes[n].astype(float)
        lo, hi = wilson_interval(float(a.sum()), len(a))
        out["plans"][n] = dict(survival=float(a.mean()), lo=lo, hi=hi, runs=len(a))
    for i, n in enumerate(names):
        for m in names[i + 1:]:
            d = outcomes[n].astype(float) - outcomes[m].astype(float)
            per = d.reshape(clusters, -1).mean(1) if clusters > 1 else d
            se = float(per.std(ddof=1) / np.sqrt(len(per)))
            out["differences"][f"{n} - {m}"] = dict(mean=float(d.mean()), lo=float(d.mean() - z * se),
                                                     hi=float(d.mean() + z * se), se=se)
    return out


def paired_markdown(summary: dict[str, Any], reference: list[str]) -> str:
    """The survival table and the differences of every plan against the ``reference`` plans."""
    L = ["| plan | P0 HVU survival [95 %] | runs |", "|---|---|---|"]
    for n, r in summary["plans"].items():
        L.append(f"| {n} | {r['survival']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}] | {r['runs']} |")
    L += ["", "| paired difference | mean [95 %] |", "|---|---|"]
    for k, r in summary["differences"].items():
        a, b = k.split(" - ")
        if b in reference or a in reference:
            L.append(f"| {k} | {r['mean']:+.3f} [{r['lo']:+.3f}, {r['hi']:+.3f}] |")
    return "\n".join(L)


def plan_compute(path: str | Path) -> dict[str, Any] | None:
    """The compute of the ``swarm optimize`` run that wrote the plan file ``path``, read from the
    ``results.json`` beside it (None when there is none): ``wall_s``, ``iterations`` (Adam
    iterations over every start), ``rollouts`` (deterministic rollouts, or in mode P0 the P0
    realisations of the objective: its evaluations x its sample), ``validation_runs`` (P0 runs
    of the iterates' validation, from ``p0_selection.json``). A plan started from another
    plan (``--starts init``) counts its own run only."""
    import json

    folder = Path(path).parent
    res = folder / "results.json"
    if not res.exists():
        return None
    r = json.loads(res.read_text())
    cfg = {}
    cfg_file = folder / "config.yaml"
    if cfg_file.exists():
        import yaml

        cfg = (yaml.safe_load(cfg_file.read_text()) or {}).get("optimize", {})
    p0_runs = int(cfg.get("p0_runs", 0)) if r.get("mode") == "P0" else 1
    sel = folder / "p0_selection.json"
    val = sum(int(row["p0_runs"]) for row in json.loads(sel.read_text())["rows"]) if sel.exists() else 0
    return dict(wall_s=float(r["wall_s"]), iterations=int(sum(s["iterations"] for s in r.get("starts", []))),
                rollouts=int(r["n_rollouts"]) * p0_runs, validation_runs=val, mode=r.get("mode"),
                init=cfg.get("init"))


def best_plan_markdown(summary: dict[str, Any], compute: dict[str, dict[str, Any] | None]) -> str:
    """Each plan's P0 survival, its paired difference to the best plan (the highest survival) with
    the 95 % interval, and the compute of the run that made it (:func:`plan_compute`)."""
    plans = summary["plans"]
    best = max(plans, key=lambda n: plans[n]["survival"])
    L = [f"| plan | P0 HVU survival [95 %] | minus the best ({best}) [95 %] | wall s | Adam iterations | "
         "model rollouts / P0 realisations | P0 validation runs |", "|---|---|---|---|---|---|---|"]
    for n, r in sorted(plans.items(), key=lambda kv: -kv[1]["survival"]):
        if n == best:
            diff = "0 (best)"
        else:
            d = summary["differences"].get(f"{n} - {best}")
            if d is None:
                d = summary["differences"][f"{best} - {n}"]
                d = dict(mean=-d["mean"], lo=-d["hi"], hi=-d["lo"])
            diff = f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]"
        c = compute.get(n)
        cols = (f"{c['wall_s']:.0f} | {c['iterations']} | {c['rollouts']:,} | {c['validation_runs']:,}" if c
                else "? | ? | ? | ?")
        L.append(f"| {n} | {r['survival']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}] | {diff} | {cols} |")
    return "\n".join(L)
