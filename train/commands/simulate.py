"""``swarm simulate``: run a batch of engagements under a controller and summarise survival.

Example::

    swarm simulate --scenario paper_100v25 --mode P0 --runs 200 --out runs/sim
    swarm simulate --scenario small_20v5 --mode all --runs 100 --out runs/all --set t_final=30

All runs of a call start from one seeded initial layout (``--layout-seed``) so that the modes,
and any two controllers, are compared on the same engagement; P0 runs differ only in their
random removals. ``--mode all`` runs P0-P3 on that same layout and draws them on one figure.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import torch
from tqdm.auto import tqdm

from agents import resolve_controller
from agents.policy import SB3_ZIP_NOTE
from swarm_env import MODES, Simulator, initial_layout, load_scenario
from swarm_env.plots import plot_survival
from swarm_env.stats import mean_interval, survival_curves, wilson_interval

from ..runs import make_run_dir, write_json
from ._args import positive_int

NAME = "simulate"
HELP = "Simulate engagements (stationary defenders by default) and report survival at t_f."


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["t_final=30", "lambda_d=1e-1"]`` -> dict, values parsed as YAML scalars."""
    import yaml

    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. --set t_final=30")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="small_20v5", help="scenario name or YAML path (default small_20v5)")
    p.add_argument("--mode", default="P0", choices=[*MODES, "all"], help="model mode, or 'all' for P0-P3")
    p.add_argument("--runs", type=positive_int, default=200, help="P0 realisations (deterministic modes run once)")
    p.add_argument("--controller", default="stationary",
                   help=f"controller (name, trajectory file or run folder; default stationary; {SB3_ZIP_NOTE})")
    p.add_argument("--seed", type=int, default=0, help="seed of the P0 draws")
    p.add_argument("--layout-seed", type=int, default=0, help="seed of the initial layout shared by all runs")
    p.add_argument("--set", dest="overrides", action="append", metavar="KEY=VALUE", help="scenario field override")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--out", default="runs/simulate", help="output folder")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="torch threads (default 1: on a busy 2-core machine more threads stall)")


def simulate_mode(scenario, mode: str, runs: int, seed: int, layout, controller, dtype, progress=None) -> dict[str, Any]:
    """Run one mode from one layout; return the summary and the survival curves."""
    batch = runs if mode == "P0" else 1
    sim = Simulator(scenario, batch_size=batch, seed=seed, dtype=dtype, mode=mode)
    sim.reset(attacker_pos=layout[0], defender_pos=layout[1])
    if hasattr(controller, "reset"):
        controller.reset(sim)

    def ctrl(state):
        if progress is not None:
            progress.update(1)
        return controller(state)

    ctrl.open_loop = getattr(controller, "open_loop", False)  # type: ignore[attr-defined]
    t0 = time.perf_counter()
    with torch.no_grad():
        hist = sim.rollout(ctrl)
    elapsed = time.perf_counter() - t0
    fin = hist.final
    hvu = fin.hvu_q.double().cpu().numpy()
    att_destroyed = (scenario.n_attackers - fin.attacker_q.double().sum(-1)).cpu().numpy()
    def_lost = (scenario.n_defenders - fin.defender_q.double().sum(-1)).cpu().numpy()
    summary: dict[str, Any] = {
        "mode": mode,
        "runs": batch,
        "hvu_survival": float(hvu.mean()),
        "attackers_destroyed": mean_interval(att_destroyed)[0],
        "defenders_lost": mean_interval(def_lost)[0],
        "attackers_surviving": float(scenario.n_attackers - att_destroyed.mean()),
        "defenders_surviving": float(scenario.n_defenders - def_lost.mean()),
        "wall_time_s": elapsed,
    }
    if mode == "P0":
        summary["hvu_survival_ci95"] = list(wilson_interval(float(hvu.sum()), batch))
        summary["attackers_destroyed_ci95"] = list(mean_interval(att_destroyed)[1:])
        summary["defenders_lost_ci95"] = list(mean_interval(def_lost)[1:])
    return {"summary": summary, "curves": survival_curves(hist)}


def run(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise ValueError(f"--runs must be >= 1, got {args.runs}")
    torch.set_num_threads(max(1, args.threads))
    scenario = load_scenario(args.scenario, **parse_overrides(args.overrides))
    dtype = getattr(torch, args.dtype)
    modes = list(MODES) if args.mode == "all" else [args.mode]
    out = make_run_dir(args.out, {"command": "simulate", "scenario": scenario.to_dict(), **{
        k: v for k, v in vars(args).items() if k not in ("func",)}}, seed=args.seed)
    layout = initial_layout(scenario, args.layout_seed, dtype=dtype)
    controller = resolve_controller(args.controller, scenario)
    results, curves = {}, {}
    with tqdm(total=len(modes) * scenario.n_steps, desc=f"simulate {scenario.name}", unit="step", mininterval=0.5) as bar:
        for mode in modes:
            bar.set_postfix_str(mode)
            r = simulate_mode(scenario, mode, args.runs, args.seed, layout, controller, dtype, progress=bar)
            results[mode] = r["summary"]
            curves[mode] = r["curves"]
    _print_table(scenario, results)
    write_json(out / "results.json", {
        "scenario": scenario.name,
        "controller": args.controller,
        "t_final": scenario.t_final,
        "results": results,
        "curves": {m: c.to_dict() for m, c in curves.items()},
    })
    plot_survival(curves, out / "survival.png",
                  title=f"{scenario.name}: {args.controller} defenders ({', '.join(modes)}; P0 over {args.runs} runs)")
    print(f"wrote {out / 'results.json'} and {out / 'survival.png'}")
    return 0


def _print_table(scenario, results: dict[str, dict[str, Any]]) -> None:
    print(f"\n{scenario.name}: N={scenario.n_attackers} attackers, M={scenario.n_defenders} defenders, t_f={scenario.t_final}")
    print(f"{'mode':<5} {'runs':>5} {'HVU survival at t_f':>28} {'attackers left':>15} {'defenders left':>15}")
    for mode, r in results.items():
        hvu = f"{r['hvu_survival']:.3f}"
        if "hvu_survival_ci95" in r:
            lo, hi = r["hvu_survival_ci95"]
            hvu += f" [{lo:.3f}, {hi:.3f}]"
        print(f"{mode:<5} {r['runs']:>5} {hvu:>28} {r['attackers_surviving']:>15.2f} {r['defenders_surviving']:>15.2f}")
    print()


__all__ = ["parse_overrides", "simulate_mode"]
