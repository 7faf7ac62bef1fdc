"""The timestep-0 row of a fine-tuning run's log is the behaviour-cloned policy (issue 28 item 3).

Re-evaluates the run's candidate 0 (the policy saved by the timestep-0 evaluation, after behaviour
cloning and before any PPO update) with the run's own evaluation settings and checks that it gives
the log's first row exactly (the same P0 draws: the evaluation is seeded).

    python benchmarks/issue28/check_t0.py runs/ft_student
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import yaml


def main() -> None:
    torch.set_num_threads(1)
    from swarm_env import load_scenario
    from train.config import load_train_config
    from train.evaluation import evaluate_training
    from train.trainers.selection import candidate_controller

    run = Path(sys.argv[1])
    raw = yaml.safe_load((run / "config.yaml").read_text())
    cfg = load_train_config(raw.get("train", raw))
    first = json.loads((run / "eval_history.json").read_text())[0]
    if first["timesteps"] != 0:
        raise SystemExit(f"{run}: the log's first row is at {first['timesteps']} timesteps, not 0")
    res = evaluate_training(candidate_controller(run, cfg, 0), cfg, load_scenario(cfg.scenario, **cfg.scenario_overrides))
    a, b = first["hvu_survival"]["mean"], res["hvu_survival"]["mean"]
    print(f"log at timestep 0: {a:.4f} over {first['runs']} runs; candidate 0 re-evaluated: {b:.4f} over {res['runs']} runs")
    print("equal" if a == b else "DIFFERENT")
    sys.exit(0 if a == b else 1)


if __name__ == "__main__":
    main()
