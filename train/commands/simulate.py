"""``swarm simulate``: run a batch of engagements under a controller and summarise survival.

Example::

    swarm simulate --scenario paper_100v25 --mode P0 --runs 200 --out runs/sim
    swarm simulate --scenario small_20v5 --mode all --runs 100 --out runs/all --set t_final=30

All runs of a call start from one seeded initial layout (``--layout-seed``) so that the modes,
and any two controllers, are compared on the same engagement; P0 runs differ only in their
random removals. ``--mode all`` runs P0-P3 on that same layout and draws them on one figure.

Writes ``results.json`` (per mode the summary of ``swarm evaluate``: ``hvu_survival``,
``attackers_destroyed``, ``defenders_lost`` as ``{mean, lo, hi}`` with 95 % intervals, ``wall_s``
...), ``curves.csv`` (the survival curves, one row per mode and time) and ``survival.png``; the
folder holds ``INCOMPLETE`` until they are all written.
"""

from __future__ import annotations

import argparse
from typing import Any

from ._args import MODES, SB3_ZIP_NOTE, add_no_progress, add_set, add_threads, load_scenario_set, positive_int, seed
from ._progress import Counted, options, step_bar

NAME = "simulate"
HELP = "Simulate engagements (stationary defenders by default) and report survival at t_f."
CONTROLLER_HELP = ("controller: stationary, greedy, screen, random, a trajectory file (.npz) or `swarm optimize` run "
                   "folder, plan:PATH, mpc[:PATH], or a `swarm train` run folder")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="small_20v5", help="scenario name or YAML path")
    p.add_argument("--mode", default="P0", choices=[*MODES, "all"], help="model mode, or 'all' for P0-P3")
    p.add_argument("--runs", type=positive_int, default=200, help="P0 realisations (deterministic modes run once); at "
                   "most what this machine's memory holds (the error says how many)")
    p.add_argument("--controller", default="stationary", help=f"{CONTROLLER_HELP} ({SB3_ZIP_NOTE})")
    p.add_argument("--seed", type=seed, default=0, help="seed of the P0 draws (0 to 2**63 - 1)")
    p.add_argument("--layout-seed", type=seed, default=0, help="seed of the initial layout shared by all runs")
    add_set(p)
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="precision")
    p.add_argument("--out", default="runs/simulate", help="output folder")
    add_threads(p)
    add_no_progress(p)


def run(args: argparse.Namespace) -> int:
    from ..limits import check_memory, rollout_bytes

    scenario, _ = load_scenario_set(args.scenario, args.overrides)
    modes = list(MODES) if args.mode == "all" else [args.mode]
    check_memory(f"--runs {args.runs}", args.runs if "P0" in modes else 1,  # before torch is imported
                 rollout_bytes(scenario, 8 if args.dtype == "float64" else 4), "the batch")

    import torch

    from agents import resolve_controller
    from swarm_env.viz.plots import plot_survival
    from train.evaluation import evaluate_controller, summary

    from ..runs import incomplete, make_run_dir, write_curves_csv, write_json
    from ._args import set_threads

    set_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    out = make_run_dir(args.out, {"simulate": options(args), "scenario": scenario.to_dict()}, seed=args.seed)
    controller = resolve_controller(args.controller, scenario)
    results, curves = {}, {}
    with incomplete(out):
        with step_bar(len(modes) * scenario.n_steps, f"simulate {scenario.name}", not args.no_progress) as bar:
            for mode in modes:
                bar.set_postfix_str(mode)
                r = evaluate_controller(Counted(controller, bar), scenario, mode, args.runs, args.seed,
                                        args.layout_seed, dtype=dtype)
                results[mode] = summary(r, curves=False)
                curves[mode] = r["curves"]
        _print_table(scenario, results)
        write_json(out / "results.json", {"scenario": scenario.name, "controller": args.controller,
                                          "t_final": scenario.t_final, "results": results, "curves": "curves.csv"})
        write_curves_csv(out / "curves.csv", curves)
        plot_survival(curves, out / "survival.png",
                      title=f"{scenario.name}: {args.controller} defenders ({', '.join(modes)}; P0 over {args.runs} runs)")
    print(f"wrote {out / 'results.json'}, {out / 'curves.csv'} and {out / 'survival.png'}")
    return 0


def _print_table(scenario, results: dict[str, dict[str, Any]]) -> None:
    print(f"\n{scenario.name}: N={scenario.n_attackers} attackers, M={scenario.n_defenders} defenders, t_f={scenario.t_final}")
    print(f"{'mode':<5} {'runs':>5} {'HVU survival at t_f':>28} {'attackers destroyed':>20} {'defenders lost':>15}")
    for mode, r in results.items():
        h = r["hvu_survival"]
        hvu = f"{h['mean']:.3f}" + (f" [{h['lo']:.3f}, {h['hi']:.3f}]" if mode == "P0" else "")
        att = r["attackers_destroyed"]["mean"]
        dfd = r["defenders_lost"]["mean"]
        print(f"{mode:<5} {r['runs']:>5} {hvu:>28} {att:>20.2f} {dfd:>15.2f}")
    print()
