"""Held-out, paired comparison of SB3 policies with greedy pursuit (issue 28's "must show").

small_20v5 (or the run's scenario), P0, L held-out attacker layouts (never used to fit anything)
against the defenders of layout seed 0, R runs each, one simulator seed: every controller meets the
same layouts and P0 draws. Prints each controller's HVU survival (mean over layouts, normal 95 %
interval) and its paired difference to greedy (mean of per-layout differences, t interval over the
layouts). Policies: a run folder's final policy (``policy.pt``), its ``best_policy.pt``, and any of
its checkpoint states (``checkpoints/ckpt_*_state.pt``, rebuilt from config.yaml, weights only).

    python benchmarks/issue28/heldout_pair.py runs/ppo_mappo_small [--layouts 20 --runs 50 --ckpt all]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--layouts", type=int, default=20)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt", default="", help="'all' or comma-separated timesteps of checkpoint states")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)

    from agents import resolve_controller
    from agents.policy import PolicyController
    from swarm_env import load_scenario
    from swarm_env.sim.rng import heldout_layout_seeds
    from train.config import load_train_config
    from train.evaluation import evaluate_controller
    from train.trainers.sb3 import _load_state, _make_env, build_model
    from train.trainers.selection import paired_difference

    run = Path(a.run)
    import yaml

    raw = yaml.safe_load((run / "config.yaml").read_text())
    cfg = load_train_config(raw.get("train", raw))
    sc = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    layouts = heldout_layout_seeds(a.layouts)
    ctrls = {"greedy": resolve_controller("greedy", sc)}
    if (run / "policy.pt").exists():
        ctrls["final (policy.pt)"] = PolicyController.load(run, best=False)
    if (run / "best_policy.pt").exists():
        ctrls["best_policy.pt"] = PolicyController.load(run, best=True)
    if a.ckpt:
        states = sorted((run / "checkpoints").glob("ckpt_*_state.pt"))
        want = None if a.ckpt == "all" else {int(x) for x in a.ckpt.split(",")}
        venv = _make_env(cfg.model_copy(update={"n_envs": 1}))
        for st in states:
            n = int(st.name.split("_")[1])
            if want is not None and n not in want:
                continue
            model = build_model(cfg, venv, None)
            _load_state(model, st)
            ctrls[f"checkpoint {n}"] = PolicyController.from_model(cfg, model.policy, None, name=f"ckpt {n}")
    rows, by = [], {}
    for name, c in ctrls.items():
        t0 = time.perf_counter()
        res = evaluate_controller(c, sc, mode="P0", runs=a.runs, seed=a.seed, layout_seed=0, attacker_layouts=layouts)
        by[name] = np.asarray(res["hvu_survival_by_layout"])
        rows.append({"controller": name, "hvu_survival": res["hvu_survival_layout_mean"],
                     "wall_s": time.perf_counter() - t0})
    for r in rows:
        r["minus_greedy"] = paired_difference(by[r["controller"]], by["greedy"])
        s, d = r["hvu_survival"], r["minus_greedy"]
        print(f"{r['controller']:>24}: {s['mean']:.3f} [{s['lo']:.3f}, {s['hi']:.3f}]   minus greedy "
              f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]   ({r['wall_s']:.0f} s)")
    if a.out:
        Path(a.out).write_text(json.dumps({"layouts": layouts, "runs": a.runs, "seed": a.seed, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
