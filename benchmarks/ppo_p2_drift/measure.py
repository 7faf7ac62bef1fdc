"""Drift of a PPO run's defenders: deterministic P2 rollout on layout seed 0, per checkpoint.

python runs/drift/measure.py RUN [RUN ...]   -> a table per run (and the greedy base once)
Distances in metres: defenders' mean distance to the HVU, and to the nearest attacker whose
P2 Q is above 0.1 (the "live" part of the swarm), at t = 10, 20, ..., 60 s; |a_res|: mean
norm of the policy's residual (deterministic) action over the rollout, units of u_max.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from agents import resolve_controller
from agents.policy import PolicyController, load_policy_file, read_run_config
from train.evaluation import evaluate_controller
from train.runs import read_state_file

TIMES = (10, 20, 30, 40, 50, 60)


def rollout(ctrl, scenario):
    out = evaluate_controller(ctrl, scenario, mode="P2", runs=1, layout_seed=0, record_positions=True)
    pos = out["positions"]
    return out, pos["defender_pos"], pos["attacker_pos"], pos["attacker_q"], pos["hvu_pos"]


SHAPING = 0.05


def measure(ctrl, scenario, dt):
    out, d, a, aq, hvu = rollout(ctrl, scenario)
    q0 = out["hvu_survival"]["mean"]
    kills = float(aq.shape[1] - aq[-1].sum())
    # the training return (undiscounted) of the survival reward: Q_0(t_f) - 1 + shaping * attackers' Q removed
    row = {"Q0_P2": q0, "ret": q0 - 1 + SHAPING * kills, "kills": kills}
    for ts in TIMES:
        k = min(round(ts / dt), d.shape[0] - 1)
        dh = np.linalg.norm(d[k] - hvu[None], axis=-1).mean()
        live = aq[k] > 0.1
        if live.any():
            dd = np.linalg.norm(d[k][:, None] - a[k][None, live], axis=-1).min(1).mean()
        else:
            dd = float("nan")
        row[f"hvu@{ts}"] = dh
        row[f"att@{ts}"] = dd
    return row


def fmt(name, row):
    cells = [f"{row['Q0_P2']:.3f}", f"{row['kills']:.1f}", f"{row['ret']:+.3f}"] + [f"{row[f'hvu@{t}']:.0f}/{row[f'att@{t}']:.0f}" for t in TIMES]
    return f"| {name} | " + " | ".join(cells) + " |"


def main(runs):
    from swarm_env import load_scenario

    header = "| policy | Q_0(t_f) P2 | attackers' Q removed | return (survival) | " + " | ".join(f"t={t}s HVU/att" for t in TIMES) + " |"
    printed_base = set()
    for run in runs:
        run = Path(run)
        _, folder, cfg = read_run_config(run)
        sc = load_scenario(cfg.scenario, **cfg.scenario_overrides)
        global SHAPING
        SHAPING = cfg.env.shaping_attackers
        print(f"\n{run}  (env.mode={cfg.env.mode}, reward={cfg.env.reward}, shaping_attackers={cfg.env.shaping_attackers})")
        print(header)
        print("|" + "---|" * (len(TIMES) + 4))
        if cfg.policy.residual and cfg.scenario not in printed_base:
            base = resolve_controller(cfg.policy.residual, sc)
            print(fmt(f"base ({cfg.policy.residual})", measure(base, sc, sc.dt)))
        policy = load_policy_file(folder / "policy.pt", cfg)
        ckpts = sorted((folder / "checkpoints").glob("ckpt_*_state.pt"))
        for f in ckpts:
            data = read_state_file(f)
            policy.load_state_dict(data["params"]["policy"])
            policy.set_training_mode(False)
            ctrl = PolicyController(policy, layout=cfg.layout, k_attackers=cfg.env.k_attackers,
                                    k_defenders=cfg.env.k_defenders, obs_clip=cfg.env.obs_clip,
                                    action_repeat=cfg.env.action_repeat, residual=cfg.policy.residual)
            n = int(data["num_timesteps"])
            # mean |residual| along the policy's own rollout
            row = measure(ctrl, sc, sc.dt)
            print(fmt(f"{n:,}", row) + f"  log_std={policy.log_std.detach().mean().item():.2f}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(sys.argv[1:])
