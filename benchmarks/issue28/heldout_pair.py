"""Held-out, paired comparison of trained policies with greedy pursuit (issue 28's "must show").

small_20v5 (or the first run's scenario), P0, L held-out attacker layouts (never used to fit anything)
against the defenders of layout seed 0, R runs each, one simulator seed: every controller meets the
same layouts and P0 draws. Prints each controller's HVU survival (mean over layouts, normal 95 %
interval) and its paired difference to greedy and to the reference row (``--ref``: mean of per-layout
differences, t interval over the layouts).

Rows, per run folder (any trainer: SB3, apg, dagger): its final policy (``policy.pt``), the policy the
folder loads (``best_policy.pt``, what model selection installed), with ``--ckpt`` any of its SB3
checkpoint states (``checkpoints/ckpt_*_state.pt``, rebuilt from config.yaml), with ``--candidates``
any of its model-selection candidates (``candidates/<n>_policy.pt``); ``--with SPEC`` adds any
controller :func:`agents.resolve_controller` knows (a run folder, ``plan:PATH``, ``mpc:PATH``, a name).
Weights only everywhere (no pickle).

    python benchmarks/issue28/heldout_pair.py runs/ppo_mappo_small [--layouts 20 --runs 50 --ckpt all]
    python benchmarks/issue28/heldout_pair.py runs/ppo_finetune --with runs/dagger_mpc_early_small \\
        --ref runs/dagger_mpc_early_small --candidates all
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def _wanted(arg: str, have: list[int], what: str) -> list[int]:
    if not arg:
        return []
    if arg == "all":
        return have
    want = [int(x) for x in arg.split(",")]
    missing = sorted(set(want) - set(have))
    if missing:
        raise SystemExit(f"--{what}: no {what} at {missing} (the run has {have})")
    return want


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="*", help="`swarm train` run folders")
    ap.add_argument("--with", dest="extra", action="append", default=[],
                    help="another controller spec (run folder, plan:PATH, mpc:PATH, a name); repeatable")
    ap.add_argument("--ref", action="append", default=[],
                    help="another reference row (its name as printed, or a --with spec); repeatable")
    ap.add_argument("--scenario", default=None, help="the scenario when no run folder is given")
    ap.add_argument("--layouts", type=int, default=20)
    ap.add_argument("--runs", dest="n_runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt", default="", help="SB3 checkpoint states: 'all' or comma-separated timesteps")
    ap.add_argument("--candidates", default="", help="model-selection candidates: 'all' or comma-separated steps")
    ap.add_argument("--no-greedy", action="store_true", help="leave the greedy row out (differences to --ref only)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--rows-from", action="append", default=[],
                    help="an earlier --out file of the same layouts, runs and seed: its rows join these (the same "
                         "draws: every row is one evaluate_controller call with the same seed); repeatable")
    a = ap.parse_args()
    torch.set_num_threads(1)

    import yaml

    from agents import resolve_controller
    from agents.policy import PolicyController
    from swarm_env import load_scenario
    from swarm_env.sim.rng import heldout_layout_seeds
    from train.config import load_train_config
    from train.evaluation import evaluate_controller
    from train.trainers.selection import Candidates, candidate_controller, paired_difference

    if not a.runs and not a.scenario:
        raise SystemExit("give a run folder or --scenario NAME")
    cfgs = {}
    for r in a.runs:
        run = Path(r)
        if not (run / "config.yaml").exists():
            raise SystemExit(f"{run}: no config.yaml (not a `swarm train` run folder)")
        raw = yaml.safe_load((run / "config.yaml").read_text())
        cfgs[run] = load_train_config(raw.get("train", raw))
    first = next(iter(cfgs.values()), None)
    sc = load_scenario(a.scenario or first.scenario, **({} if a.scenario else first.scenario_overrides))
    layouts = heldout_layout_seeds(a.layouts)
    import hashlib

    def digest(p: Path) -> str:
        return hashlib.sha256(p.read_bytes()).hexdigest()

    files: dict[str, str] = {}  # row -> sha256 of its policy file (rows of identical files are evaluated once)
    ctrls = {} if a.no_greedy else {"greedy": resolve_controller("greedy", sc)}
    for spec in a.extra:
        ctrls[spec] = resolve_controller(spec, sc)
    for run, cfg in cfgs.items():
        tag = run.name
        finished = (run / "results.json").exists()
        if not finished:  # best_policy.pt is only the best-so-far of a run still training
            print(f"{run}: still training (no results.json): its candidates and checkpoints only")
        for n in _wanted(a.candidates, Candidates(run).steps(), "candidates"):
            ctrls[f"{tag} candidate {n}"] = candidate_controller(run, cfg, n)
            files[f"{tag} candidate {n}"] = digest(Candidates(run).path(n))
        if finished and (run / "policy.pt").exists():
            ctrls[f"{tag} final"] = resolve_controller(str(run / "policy.pt"), sc)
            files[f"{tag} final"] = digest(run / "policy.pt")
        if finished and (run / "best_policy.pt").exists():
            ctrls[f"{tag} loads (best_policy.pt)"] = resolve_controller(str(run / "best_policy.pt"), sc)
            files[f"{tag} loads (best_policy.pt)"] = digest(run / "best_policy.pt")
        states = {int(p.name.split("_")[1]): p for p in sorted((run / "checkpoints").glob("ckpt_*_state.pt"))}
        want = _wanted(a.ckpt, sorted(states), "ckpt")
        if want:
            if cfg.algo in ("apg", "dagger"):
                raise SystemExit(f"--ckpt: {run} is an {cfg.algo} run; use --candidates")
            from train.trainers.sb3 import _load_state, _make_env, build_model

            venv = _make_env(cfg.model_copy(update={"n_envs": 1}))
            for n in want:
                model = build_model(cfg, venv, None)
                _load_state(model, states[n])
                ctrls[f"{tag} checkpoint {n}"] = PolicyController.from_model(cfg, model.policy, None, name=f"ckpt {n}")
    refs = [] if a.no_greedy else ["greedy"]
    known = set(ctrls)
    for f in a.rows_from:
        known |= set(json.loads(Path(f).read_text())["by_layout"])
    for ref in a.ref:
        if ref not in known:
            raise SystemExit(f"--ref {ref!r}: not a row (rows: {sorted(known)})")
        if ref not in refs:
            refs.append(ref)
    if not refs:
        raise SystemExit("--no-greedy needs --ref ROW")
    rows, by = [], {}
    for f in a.rows_from:
        old = json.loads(Path(f).read_text())
        if (old["layouts"], old["runs"], old["seed"]) != (layouts, a.n_runs, a.seed):
            raise SystemExit(f"--rows-from {f}: other draws (layouts/runs/seed differ); rerun with the same "
                             "--layouts, --runs and --seed")
        for r in old["rows"]:
            if r["controller"] not in by:
                by[r["controller"]] = np.asarray(old["by_layout"][r["controller"]])
                rows.append({k: v for k, v in r.items() if k != "minus"})
    for name, c in ctrls.items():
        if name in by:  # an earlier file's row (greedy, say): the same draws, not evaluated again
            continue
        same = next((n for n, f in files.items() if n in by and f == files.get(name)), None) if name in files else None
        if same is not None:  # the same policy file as a row already evaluated (best_policy.pt = a candidate)
            by[name] = by[same]
            rows.append({**next(r for r in rows if r["controller"] == same), "controller": name, "same_file_as": same})
            print(f"  {name}: the same file as {same!r} (not evaluated again)", flush=True)
            continue
        t0 = time.perf_counter()
        res = evaluate_controller(c, sc, mode="P0", runs=a.n_runs, seed=a.seed, layout_seed=0, attacker_layouts=layouts)
        by[name] = np.asarray(res["hvu_survival_by_layout"])
        rows.append({"controller": name, "hvu_survival": res["hvu_survival_layout_mean"],
                     "wall_s": time.perf_counter() - t0})
        s = res["hvu_survival_layout_mean"]
        print(f"  evaluated {name}: {s['mean']:.3f} ({rows[-1]['wall_s']:.0f} s)", flush=True)
    for r in rows:
        r["minus"] = {ref: paired_difference(by[r["controller"]], by[ref]) for ref in refs}
        s = r["hvu_survival"]
        diffs = "   ".join(f"minus {ref} {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]" for ref, d in r["minus"].items())
        print(f"{r['controller']:>44}: {s['mean']:.3f} [{s['lo']:.3f}, {s['hi']:.3f}]   {diffs}   ({r['wall_s']:.0f} s)")
    if a.out:
        Path(a.out).write_text(json.dumps({"layouts": layouts, "runs": a.n_runs, "seed": a.seed, "refs": refs,
                                           "by_layout": {k: v.tolist() for k, v in by.items()}, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
