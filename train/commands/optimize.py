"""``swarm optimize``: open-loop Bernstein optimisation of the defenders' trajectories.

Writes into ``--out``: ``trajectory.npz`` (control points, for ``swarm evaluate --controller``),
``results.json`` (objective, 1 - Q_0(t_f), per-start results, history, timings),
``trajectories.png`` (stationary against optimised, top view), ``survival.png`` (both in the
optimisation mode), ``objective.png`` (objective against iteration), ``checkpoint.pt``
(``--resume`` continues from it; Ctrl-C writes it at the next iteration boundary), with
``--p0-select-every`` > 0 (the default) ``p0_selection.csv`` / ``.json`` (each validated iterate's
objective and P0 survival), ``p0_selection.png`` and ``trajectory_model_best.npz`` (the iterate the
model itself ranks best; ``trajectory.npz`` is the best under P0), plus the run folder files of
:func:`train.runs.make_run_dir`.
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
HELP = ("optimise open-loop Bernstein defender trajectories (P1/P2/P3 by autograd through the simulator, P0 by "
        "Monte Carlo), the iterates validated in P0")


parse_overrides = parse_set  # ``--set`` items -> scenario field overrides (kept for reproduce)

_count0 = int_range(0, 10_000_000, "count")
_count2 = int_range(2, 10_000_000, "count")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None, help="scenario name or YAML path (default paper_100v25)")
    p.add_argument("--task", default=None, metavar="SUITE:TASK",
                   help="plan for a benchmark task's held-out draw instead of --scenario / --layout-seed (e.g. "
                        "paper_calibrated:paper_50v50; the draw's scenario and initial state as `swarm benchmark` "
                        "builds them)")
    p.add_argument("--draw", type=int_range(0, 1_000_000, "draw"), default=0,
                   help="--task: which held-out draw (0: the first, the benchmark's draw 0; default 0)")
    p.add_argument("--mode", default="P2", choices=["P0", "P1", "P2", "P3"],
                   help="model optimised: P1/P2/P3 by autograd through the simulator, or P0 (E_P0[HVU survival] by "
                        "sample-average approximation with a pathwise + score-function gradient; start it from a P2 "
                        "plan: --starts init --init PLAN.npz)")
    p.add_argument("--order", type=int_range(1, FIXED["order"], "order"), default=15,
                   help=f"Bernstein order n (1 to {FIXED['order']}; the paper's is 15)")
    p.add_argument("--out", required=True, help="run folder (holds checkpoint.pt: --resume continues from it)")
    p.add_argument("--layout-seed", type=seed, default=0, help="seed of the one initial layout optimised for")
    p.add_argument("--iters", type=iterations, default=100, help="Adam iterations from the heuristic start")
    p.add_argument("--stationary-iters", type=iterations, default=10, help="Adam iterations from the stationary start")
    p.add_argument("--starts", default="heuristic,stationary",
                   help="comma-separated starts, in order: heuristic, stationary, init (needs --init)")
    p.add_argument("--init", default=None, help="trajectory file (a trajectory.npz) the 'init' start begins from")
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
    p.add_argument("--p0-select-every", type=_count0, default=5,
                   help="validate every k-th iterate (and each start's last and model-best) in P0 on fixed validation "
                        "draws (a seed no evaluation uses) and return the best under P0; 0: return the model's best "
                        "(default 5)")
    p.add_argument("--p0-select-runs", type=_count2, default=200,
                   help="P0 validation draws per layout (the finalists' when screening; default 200)")
    p.add_argument("--p0-screen-runs", type=_count0, default=50,
                   help="screen every validated iterate on the first n validation draws and fly only the finalists "
                        "on all --p0-select-runs (0, or n >= --p0-select-runs: no screen; default 50)")
    p.add_argument("--p0-finalists", type=int_range(1, 10_000, "p0_finalists"), default=3,
                   help="the screen's best iterates flown on all the validation draws (default 3)")
    p.add_argument("--p0-runs", type=_count2, default=32, help="--mode P0: realisations per layout of the sample (default 32)")
    p.add_argument("--p0-resample-every", type=_count0, default=0,
                   help="--mode P0: new draws every this many iterations (default 0: one fixed sample, SAA)")
    p.add_argument("--time-limit", type=positive_float, default=None,
                   help="safety stop in seconds: the run checkpoints and fails (exit 3) instead of writing results "
                        "that would depend on the machine's speed; the iteration budgets are what stop a run")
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
    draw = getattr(_geometry_of(res.objective), "draw", None)
    return dict(
        scenario=res.objective.scenario.name, mode=res.objective.mode, order=tr.order,
        layout_seed=res.objective.layout_seed, **({"task_draw": draw.to_dict()} if draw is not None else {}),
        objective_name=res.objective.objective, w_attackers=res.objective.w_attackers,
        layouts=res.objective.attacker_layouts,
        objective=res.info["objective"], hazard=res.info["hazard"], log10_hazard=res.info["log10_hazard"],
        one_minus_q0=res.info["one_minus_q0"],
        attackers_destroyed=res.info["attackers_destroyed"], defenders_lost=res.info["defenders_lost"],
        max_abs_accel_control_point=tr.max_abs_accel_cp(), u_max=res.objective.scenario.defender_max_accel,
        wall_s=res.wall_s, n_rollouts=res.objective.n_evals, starts=res.starts, history=res.history,
    )


def resolve_task(spec: str, draw: int = 0):
    """``SUITE:TASK`` and a draw number -> (the ``OptimizeConfig.task`` mapping, the held-out
    :class:`~swarm_env.sim.tasks.TaskDraw`): the suite read as ``swarm benchmark`` reads it, the
    draw the one it evaluates as that task's draw ``draw``."""
    from agents.optimizer import OptimizeConfig
    from agents.optimizer.run import task_draw
    from train.task_draws import load_task

    t = load_task(spec)  # the one reader of SUITE:TASK (the DAgger trainer's too)
    task = {"suite": t.suite, "data": dict(t.data)}
    return task, task_draw(OptimizeConfig(task=task, draw=int(draw)))


def _geometry_of(obj):
    return getattr(obj, "base", obj)  # a P0 objective's geometry is its base's


def run_optimisation(args: argparse.Namespace, argv: list[str] | None = None):
    """Shared by ``optimize`` and ``reproduce``: run, write the folder, return the result."""
    import torch

    from agents.optimizer import OptimizeConfig, optimize_trajectories
    from train.runs import make_run_dir, write_json

    if args.threads:
        torch.set_num_threads(args.threads)
    task, draw = None, None
    if getattr(args, "task", None):
        if args.scenario is not None or args.set or args.layout_seed or max(1, int(args.layouts or 1)) > 1:
            raise ValueError("--task: the task draw gives the scenario and the layout: drop --scenario, --set, "
                             "--layout-seed and --layouts (change the task in its suite instead)")
        task, draw = resolve_task(args.task, args.draw)
        sc, overrides = draw.scenario, {}
    else:
        sc, overrides = load_scenario_set(args.scenario or "paper_100v25", args.set)  # validate early
    from train.evaluation import check_batch

    layouts = max(1, int(args.layouts or 1))
    if args.p0_select_every:  # the validation batch: every layout's draws in one simulation
        check_batch(sc, args.p0_select_runs * layouts, f"--p0-select-runs {args.p0_select_runs}",
                    dtype=getattr(torch, args.dtype), what="the P0 validation batch")
    if args.mode == "P0":  # the sample is differentiated end to end
        from train.limits import check_memory, tape_bytes

        check_memory(f"--p0-runs {args.p0_runs}", args.p0_runs * layouts, tape_bytes(sc), "the P0 sample's tape")
    cfg = OptimizeConfig(scenario=sc.name if task else (args.scenario or "paper_100v25"), mode=args.mode, order=args.order, layout_seed=args.layout_seed,
                         iters=args.iters, stationary_iters=args.stationary_iters,
                         starts=tuple(s.strip() for s in args.starts.split(",") if s.strip()), lr=args.lr,
                         lr_final=args.lr_final, objective=args.objective, w_attackers=args.w_attackers,
                         w_defenders=args.w_defenders, layouts=args.layouts, dtype=args.dtype,
                         checkpoint_every=args.checkpoint_every, time_limit=args.time_limit, overrides=overrides,
                         p0_select_every=args.p0_select_every, p0_select_runs=args.p0_select_runs,
                         p0_screen_runs=getattr(args, "p0_screen_runs", 0), p0_finalists=getattr(args, "p0_finalists", 3),
                         p0_runs=args.p0_runs, p0_resample_every=args.p0_resample_every, init=args.init,
                         task=task, draw=int(getattr(args, "draw", 0) or 0) if task else 0)
    out = Path(args.out)
    config = {"optimize": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
              "scenario": sc.to_dict()}
    if draw is not None:
        config["task_draw"] = draw.to_dict()
    if args.resume and not (out / "checkpoint.pt").exists():
        raise FileNotFoundError(f"--resume: {out} has no checkpoint.pt (nothing to resume): run without --resume to "
                                "start afresh")
    make_run_dir(out, config, argv, seed=args.layout_seed)
    args.on_interrupt = f"checkpoint in {out / 'checkpoint.pt'}: continue with the same command and --resume"
    res = optimize_trajectories(cfg, checkpoint=out / "checkpoint.pt", resume=args.resume,
                                progress=not args.no_progress, log=lambda s: print(s, file=sys.stderr))
    res.trajectory.save(out / "trajectory.npz")
    figs = write_figures(res, out, title=f"{sc.name}: optimised in {args.mode} (order {args.order})")
    results = results_dict(res)
    if res.selection is not None:
        figs.update(write_selection(res, out))
        results["p0_selection"] = {k: v for k, v in res.selection.items() if k not in ("rows", "model_best")}
        results["p0_selection"]["model_best"] = dict(start=res.selection["model_best"]["start"],
                                                     it=res.selection["model_best"]["it"],
                                                     objective=res.selection["model_best"]["info"]["objective"])
    results["figures"] = figs
    write_json(out / "results.json", results)
    return res, results


SELECTION_COLUMNS = ("start", "it", "stage", "objective", "one_minus_q0", "p0_survival", "p0_lo", "p0_hi", "p0_survival_rb",
                     "p0_se_rb", "p0_attackers_destroyed", "p0_defenders_lost", "p0_runs")


def write_selection(res, out: Path) -> dict[str, str]:
    """The P0 validation of the iterates: ``p0_selection.csv`` / ``.json``, ``p0_selection.png`` (the
    model's objective and the P0 survival against the iteration), ``trajectory_model_best.npz``."""
    import csv
    import io

    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from swarm_env.files import atomic_write_bytes
    from train.runs import atomic_write_text, write_json

    sel, obj = res.selection, res.objective
    rows = sorted(sel["rows"], key=lambda r: (r["start"], r["it"]))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SELECTION_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "final") if k == "stage" else r[k] for k in SELECTION_COLUMNS})
    atomic_write_text(out / "p0_selection.csv", buf.getvalue())
    write_json(out / "p0_selection.json", dict(rows=rows, chosen=sel["chosen"], every=sel["every"], runs=sel["runs"],
                                               screen_runs=sel.get("screen_runs", 0),
                                               finalists=sel.get("finalists", 0), seed=sel["seed"], model_best={k: v for k, v in sel["model_best"].items()
                                                                             if k != "x"}))
    mb = sel["model_best"]
    obj.trajectory(mb["x"], objective_value=mb["info"]["objective"], one_minus_q0=mb["info"]["one_minus_q0"],
                   start=mb["start"], iteration=mb["it"], selected_by="model").save(out / "trajectory_model_best.npz")
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.8, 5.6), sharex=True)
    for k, s in enumerate(sorted({r["start"] for r in rows})):
        rs = [r for r in rows if r["start"] == s and r.get("stage", "final") == "screen"] or \
            [r for r in rows if r["start"] == s]  # the screen's curve (every validated iterate) when screening
        fin = [r for r in rows if r["start"] == s and r.get("stage", "final") == "final"] if rs[0].get("stage") == "screen" else []
        it = [r["it"] for r in rs]
        hs = [h for h in (getattr(res, "history", None) or []) if h["start"] == s]
        if hs:  # every iteration's objective, the validated ones marked
            a1.plot([h["it"] for h in hs], [h["objective"] for h in hs], lw=1, alpha=0.6, color=f"C{k}")
        a1.plot(it, [r["objective"] for r in rs], marker="o", ms=3, ls="none" if hs else "-", color=f"C{k}",
                label=f"start: {s}")
        y = [r["p0_survival_rb"] for r in rs]
        e = [1.96 * r["p0_se_rb"] for r in rs]
        a2.errorbar(it, y, yerr=e, marker="o", ms=3, capsize=2, color=f"C{k}", label=f"start: {s}"
                    + (f" (screen, {rs[0]['p0_runs']} draws)" if fin else ""))
        if fin:
            a2.errorbar([r["it"] for r in fin], [r["p0_survival_rb"] for r in fin],
                        yerr=[1.96 * r["p0_se_rb"] for r in fin], marker="s", ms=5, capsize=2, ls="none",
                        mfc="none", color=f"C{k}", label=f"finalists ({fin[0]['p0_runs']} draws)")
    ch = sel["chosen"]
    a2.plot([ch["it"]], [ch["p0_survival_rb"]], marker="*", ms=14, color="crimson", ls="none",
            label=f"selected: {ch['start']} iteration {ch['it']}")
    a2.axvline(mb["it"], color="grey", ls=":", label=f"model's best: iteration {mb['it']}")
    a1.set_ylabel(f"objective J ({obj.mode})")
    a2.set_ylabel("P0 HVU survival (95 %)")
    a2.set_xlabel("Adam iteration")
    a2.xaxis.set_major_locator(MaxNLocator(integer=True))
    a1.set_title(f"{obj.scenario.name}: the {obj.mode} objective and P0 survival of the iterates\n"
                 + (f"(screen: the first {sel['screen_runs']} of {sel['runs']} validation draws per layout, finalists: all\n"
                  "of them; the same draws for every iterate)" if sel.get("screen_runs") else
                  f"({sel['runs']} validation draws per layout, the same for every iterate)"), fontsize=10)
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    buf2 = io.BytesIO()
    fig.savefig(buf2, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out / "p0_selection.png", buf2.getvalue())
    return {"p0_selection": "p0_selection.png"}


def run(args: argparse.Namespace) -> int:
    from agents.optimizer import TimeLimitReached

    try:
        _res, results = run_optimisation(args)
    except TimeLimitReached as exc:
        print(f"swarm optimize: stopped: {exc}", file=sys.stderr)
        return 3
    print(f"{results['scenario']} {results['mode']}: 1 - Q0(tf) = {results['one_minus_q0']:.4g} "
          f"(log10 hazard {results['log10_hazard']:.4g}), max |u| control point {results['max_abs_accel_control_point']:.3g} "
          f"<= {results['u_max']:g}, {results['wall_s']:.0f} s -> {Path(args.out) / 'trajectory.npz'}")
    return 0
