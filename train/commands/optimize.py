"""``swarm optimize``: open-loop Bernstein optimisation of the defenders' trajectories.

Writes into ``--out``: ``trajectory.npz`` (control points, for ``swarm evaluate --controller``),
``results.json`` (objective, 1 - Q_0(t_f), per-start results, history, timings),
``trajectories.png`` (stationary against optimised, top view), ``survival.png`` (both in the
optimisation mode), ``objective.png`` (objective against iteration), ``checkpoint.pt``
(``--resume`` continues from it), plus the run folder files of :func:`train.runs.make_run_dir`.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..limits import FIXED
from ._args import (
    OBJECTIVES,
    add_no_progress,
    add_set,
    add_threads,
    int_range,
    iterations,
    load_scenario_set,
    parse_set,
    positive_float,
    seed,
)

NAME = "optimize"
HELP = "optimise open-loop Bernstein defender trajectories (P1/P2/P3, autograd through the simulator)"


parse_overrides = parse_set  # ``--set`` items -> scenario field overrides (kept for reproduce)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper_100v25", help="scenario name or YAML path")
    p.add_argument("--mode", default="P2", choices=["P1", "P2", "P3"], help="model optimised")
    p.add_argument("--order", type=int_range(1, FIXED["order"], "order"), default=15,
                   help=f"Bernstein order n (1 to {FIXED['order']}; the paper's is 15)")
    p.add_argument("--out", required=True, help="run folder (holds checkpoint.pt: --resume continues from it)")
    p.add_argument("--layout-seed", type=seed, default=0, help="seed of the one initial layout optimised for")
    p.add_argument("--iters", type=iterations, default=100, help="Adam iterations from the heuristic start")
    p.add_argument("--stationary-iters", type=iterations, default=10, help="Adam iterations from the stationary start")
    p.add_argument("--starts", default="heuristic,stationary", help="comma-separated starts, in order")
    p.add_argument("--lr", type=float, default=0.3, help="initial step (position units)")
    p.add_argument("--lr-final", type=float, default=0.03, help="final step (cosine decay)")
    p.add_argument("--objective", default="log_hazard", choices=list(OBJECTIVES),
                   help="log_hazard (default): log H0 - w_att log(expected attackers destroyed), exact in log "
                        "space, keeps a gradient where the HVU is already 'safe in the model'; hazard: the previous "
                        "H0 = -log Q0 + w_att sum Q^A (see agents/optimizer.py)")
    p.add_argument("--w-attackers", type=float, default=None,
                   help="weight of the attackers' term (default: 1 for log_hazard, 0 for hazard)")
    p.add_argument("--w-defenders", type=float, default=0.0, help="weight of the defenders lost (default 0)")
    p.add_argument("--layouts", type=int, default=1,
                   help="K > 1: one robust plan for the mean objective over K attacker layouts (the layout seed's "
                        "and K - 1 sampled training layouts; default 1)")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="precision (default float32)")
    p.add_argument("--time-limit", type=positive_float, default=None, help="seconds; stop iterating after this")
    p.add_argument("--checkpoint-every", type=int_range(1, FIXED["iters"], "checkpoint_every"), default=5, help="iterations between checkpoints")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    add_set(p, dest="set")
    add_threads(p)
    add_no_progress(p)


def write_figures(res, out: Path, title: str = "") -> dict[str, str]:
    """trajectories.png, survival.png and objective.png of an :class:`OptimizeResult`."""
    import matplotlib.pyplot as plt
    import torch

    from swarm_env.sim.stats import survival_curves
    from swarm_env.viz.plots import hvu_loss_text, plot_survival, plot_trajectory_panels

    obj = res.objective
    h_opt = obj.rollout(res.x)
    h_sta = obj.rollout(obj.stationary_free())
    panels = []
    for h, name in ((h_sta, "stationary"), (h_opt, "optimised")):
        one_minus = float(-torch.expm1(h.hvu_log_q[-1, 0].double()))
        panels.append((f"{name} defenders: {hvu_loss_text(one_minus)} ({obj.mode})", dict(
            attacker_pos=h.attacker_pos[:, 0].double().numpy(), defender_pos=h.defender_pos[:, 0].double().numpy(),
            attacker_q=h.attacker_q[:, 0].double().numpy(), defender_q=h.defender_q[:, 0].double().numpy(),
            hvu_pos=h.final.hvu_pos[0].double().numpy())))
    plot_trajectory_panels(panels, out / "trajectories.png", title=title)
    plot_survival({f"stationary ({obj.mode})": survival_curves(h_sta), f"optimised ({obj.mode})": survival_curves(h_opt)},
                  out / "survival.png", title=title or f"{obj.scenario.name}: survival in {obj.mode}")
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    starts = sorted({h["start"] for h in res.history})
    log_obj = obj.objective == "log_hazard"
    for s in starts:
        hs = [h for h in res.history if h["start"] == s]
        ys = [h["objective"] for h in hs] if log_obj else [max(h["objective"], 1e-300) for h in hs]
        ax.plot([h["it"] for h in hs], ys, marker="o", ms=2.5, label=f"start: {s}")
    if not log_obj:
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("J = log H0 - w_att log D" if log_obj else "J = H0 + w_att sum Q^A (log scale)")
    ax.set_title(f"{obj.scenario.name}: objective ({obj.objective}, {obj.mode}) by iteration")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "objective.png", dpi=110)
    plt.close(fig)
    return {"trajectories": "trajectories.png", "survival": "survival.png", "objective": "objective.png"}


def results_dict(res) -> dict[str, Any]:
    tr = res.trajectory
    return dict(
        scenario=res.objective.scenario.name, mode=res.objective.mode, order=tr.order,
        layout_seed=res.objective.layout_seed,
        objective_name=res.objective.objective, w_attackers=res.objective.w_attackers,
        layouts=res.objective.attacker_layouts,
        objective=res.info["objective"], hazard=res.info["hazard"], log10_hazard=res.info["log10_hazard"],
        one_minus_q0=res.info["one_minus_q0"],
        attackers_destroyed=res.info["attackers_destroyed"], defenders_lost=res.info["defenders_lost"],
        max_abs_accel_control_point=tr.max_abs_accel_cp(), u_max=res.objective.scenario.defender_max_accel,
        wall_s=res.wall_s, n_rollouts=res.objective.n_evals, starts=res.starts, history=res.history,
    )


def run_optimisation(args: argparse.Namespace, argv: list[str] | None = None):
    """Shared by ``optimize`` and ``reproduce``: run, write the folder, return the result."""
    import torch

    from agents.optimizer import OptimizeConfig, optimize_trajectories
    from train.runs import make_run_dir, write_json

    if args.threads:
        torch.set_num_threads(args.threads)
    sc, overrides = load_scenario_set(args.scenario, args.set)  # validate early
    cfg = OptimizeConfig(scenario=args.scenario, mode=args.mode, order=args.order, layout_seed=args.layout_seed,
                         iters=args.iters, stationary_iters=args.stationary_iters,
                         starts=tuple(s.strip() for s in args.starts.split(",") if s.strip()), lr=args.lr,
                         lr_final=args.lr_final, objective=args.objective, w_attackers=args.w_attackers,
                         w_defenders=args.w_defenders, layouts=args.layouts, dtype=args.dtype, checkpoint_every=args.checkpoint_every, time_limit=args.time_limit,
                         overrides=overrides)
    out = Path(args.out)
    config = {"optimize": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
              "scenario": sc.to_dict()}
    make_run_dir(out, config, argv, seed=args.layout_seed)
    res = optimize_trajectories(cfg, checkpoint=out / "checkpoint.pt", resume=args.resume,
                                progress=not args.no_progress, log=lambda s: print(s, file=sys.stderr))
    res.trajectory.save(out / "trajectory.npz")
    figs = write_figures(res, out, title=f"{sc.name}: optimised in {args.mode} (order {args.order})")
    results = results_dict(res)
    results["figures"] = figs
    write_json(out / "results.json", results)
    return res, results


def run(args: argparse.Namespace) -> int:
    _res, results = run_optimisation(args)
    print(f"{results['scenario']} {results['mode']}: 1 - Q0(tf) = {results['one_minus_q0']:.4g} "
          f"(log10 hazard {results['log10_hazard']:.4g}), max |u| control point {results['max_abs_accel_control_point']:.3g} "
          f"<= {results['u_max']:g}, {results['wall_s']:.0f} s -> {Path(args.out) / 'trajectory.npz'}")
    return 0
