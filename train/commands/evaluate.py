"""``swarm evaluate``: batched Monte Carlo (P0) or deterministic evaluation of a controller.

``--controller`` is anything :func:`agents.registry.resolve_controller` understands: ``stationary``,
a trajectory file written by ``swarm optimize`` (``trajectory.npz``) or its run folder. For a
trajectory the layout it was optimised for (its ``layout_seed``) is used unless
``--layout-seed`` says otherwise. Writes ``evaluation.json`` (``hvu_survival``,
``attackers_destroyed``, ``defenders_lost`` as ``{mean, lo, hi}`` with 95 % intervals, ``wall_s``
...; the schema of ``swarm simulate`` and ``swarm compare``), ``curves.csv``, ``survival.png`` and
``trajectories.png`` of realisation 0 into ``--out``, which holds ``INCOMPLETE`` until they are written.
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

from ..limits import SEED_MAX
from ._args import (
    MODES,
    SB3_ZIP_NOTE,
    add_no_progress,
    add_set,
    add_threads,
    int_range,
    load_scenario_set,
    positive_int,
    seed,
)
from ._progress import Counted, options, step_bar
from .simulate import CONTROLLER_HELP

NAME = "evaluate"
HELP = "evaluate a controller (stationary, trajectory file, ...) by P0 Monte Carlo or a deterministic model"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", required=True, help=f"{CONTROLLER_HELP} ({SB3_ZIP_NOTE})")
    p.add_argument("--scenario", default=None, help="scenario name or YAML path (default: the trajectory's)")
    p.add_argument("--mode", default="P0", choices=list(MODES), help="model mode")
    p.add_argument("--runs", type=positive_int, default=200, help="realisations (one batch)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the P0 draws")
    p.add_argument("--layout-seed", type=int_range(-1, SEED_MAX, "layout_seed"), default=None,
                   help="shared initial layout (default: the trajectory's, else 0); -1: one layout per run")
    p.add_argument("--heldout-layouts", type=int_range(0, None, "heldout_layouts"), default=0, metavar="L",
                   help="evaluate on L held-out attacker layouts (never used to fit anything) against the defenders "
                        "of --layout-seed, --runs draws each (default 0: the one layout); at most what this machine's "
                        "memory holds (the error says how many)")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="simulator precision (default float32)")
    add_set(p, dest="set")
    p.add_argument("--out", default=None, help="folder for evaluation.json and figures (default: print only)")
    add_threads(p)
    add_no_progress(p)


def run(args: argparse.Namespace) -> int:
    if args.scenario is not None and args.set:  # a size too large for the memory: said before torch is imported
        check_sizes(load_scenario_set(args.scenario, args.set, mode=args.mode)[0], args)
    elif args.scenario is not None and _is_name_or_file(args.scenario):
        from swarm_env.sim.scenario import load_scenario as _load

        check_sizes(_load(args.scenario, mode=args.mode), args)

    import torch

    from agents.registry import resolve_controller
    from swarm_env import load_scenario
    from train.evaluation import evaluate_controller
    from train.runs import incomplete, make_run_dir

    torch.set_num_threads(args.threads)
    ctrl = resolve_controller(args.controller, None)
    meta = getattr(getattr(ctrl, "trajectory", None), "meta", {}) or {}
    scenario = args.scenario or meta.get("config", {}).get("scenario") or meta.get("scenario")
    if scenario is None:
        raise ValueError("--scenario is required for this controller")
    if args.set:
        sc, _ = load_scenario_set(scenario, args.set, mode=args.mode)
    else:  # the trajectory's own overrides
        sc = load_scenario(scenario, **dict(meta.get("config", {}).get("overrides") or {}), mode=args.mode)
    layout = args.layout_seed if args.layout_seed is not None else int(meta.get("layout_seed", 0))
    layout = None if layout < 0 else layout
    dtype = getattr(torch, args.dtype)
    check_sizes(sc, args, layout)
    heldout = None
    if args.heldout_layouts:
        from swarm_env.sim.rng import heldout_layout_seeds

        heldout = heldout_layout_seeds(args.heldout_layouts)
        layout = 0 if layout is None else layout
    out = make_run_dir(args.out, {"evaluate": options(args), "scenario": sc.to_dict()}, seed=args.seed) if args.out else None
    with incomplete(out) if out is not None else contextlib.nullcontext():
        with step_bar(sc.n_steps, f"evaluate {sc.name} {args.mode}", not args.no_progress) as bar:
            res = evaluate_controller(Counted(ctrl, bar), sc, args.mode, args.runs, args.seed, layout,
                                      record_positions=out is not None, dtype=dtype,
                                      attacker_layouts=heldout)
        _report(res, sc, args, out)
    return 0


def _is_name_or_file(spec: str) -> bool:
    from pathlib import Path

    return not spec.endswith((".yaml", ".yml")) or Path(spec).is_file()


def check_sizes(sc, args: argparse.Namespace, layout: int | None = 0) -> None:
    """``--runs`` and ``--heldout-layouts`` against this machine's memory (:mod:`train.limits`), before the
    held-out seeds or the batch are allocated: a one-line error with the estimate and the bound."""
    from ..limits import check_memory, rollout_bytes

    per_item = rollout_bytes(sc, 8 if args.dtype == "float64" else 4, record_positions=args.out is not None)
    per_layout = args.runs if args.mode == "P0" else 1
    if args.heldout_layouts:
        check_memory(f"--heldout-layouts {args.heldout_layouts}", args.heldout_layouts, per_layout * per_item,
                     f"the batch ({per_layout} engagement(s) per layout)", unit=" layouts")
    else:
        check_memory(f"--runs {args.runs}", per_layout if layout is not None else args.runs, per_item, "the batch")


def _report(res, sc, args, out) -> None:
    """Print the summary line; with a run folder write evaluation.json, curves.csv and the figures."""
    from swarm_env.viz.plots import plot_survival, plot_trajectory_panels
    from train.evaluation import summary
    from train.runs import write_curves_csv, write_json

    s = summary(res, curves=False)
    s["controller"] = str(args.controller)
    h, a, d = s["hvu_survival"], s["attackers_destroyed"], s["defenders_lost"]
    print(f"{sc.name} {args.mode} ({s['runs']} run(s), {s['wall_s']:.1f} s): HVU survival {h['mean']:.3f} "
          f"[{h['lo']:.3f}, {h['hi']:.3f}], attackers destroyed {a['mean']:.1f} [{a['lo']:.1f}, {a['hi']:.1f}] "
          f"of {sc.n_attackers}, defenders lost {d['mean']:.1f} [{d['lo']:.1f}, {d['hi']:.1f}] of {sc.n_defenders}")
    if out is not None:
        s["curves"] = "curves.csv"
        write_json(Path(out) / "evaluation.json", s)
        write_curves_csv(Path(out) / "curves.csv", {f"{args.controller} ({args.mode})": res["curves"]})
        plot_survival({f"{args.controller} ({args.mode})": res["curves"]}, Path(out) / "survival.png",
                      title=f"{sc.name}: {args.mode}")
        plot_trajectory_panels([(f"{args.mode}, realisation 0", res["positions"])], Path(out) / "trajectories.png",
                               title=f"{sc.name}: {args.controller}", width=7.0)
