"""V(s) of a run's critic as a function of the HVU-Q feature (obs[7]) on the states of a deterministic
P2 episode (layout 0) at t = 40, 50, 59.5 s and at the terminal observation (t_f): the other features kept."""
import sys
from pathlib import Path

import numpy as np
import torch

from agents.policy import load_policy_file, read_run_config
from swarm_env.envs.vec_env import make_vec_env
from train.trainers.sb3 import ResidualVecEnv

torch.set_num_threads(1)
for run in sys.argv[1:]:
    _, folder, cfg = read_run_config(run)
    pol = load_policy_file(Path(folder) / "policy.pt", cfg)
    kw = {k: v for k, v in cfg.env_kwargs().items() if k not in ("layout_seed", "attacker_layouts")}
    venv = make_vec_env(n_envs=1, layout=cfg.layout, seed=0, layout_seed=0, **kw)
    venv = ResidualVecEnv(venv, cfg.policy.residual) if cfg.policy.residual else venv
    obs = venv.reset()
    obs_hist = []
    while True:
        with torch.no_grad():
            a, _ = pol.predict(obs, deterministic=True)
        obs_hist.append(obs)
        obs, r, d, infos = venv.step(a)
        if d.all():
            obs_hist.append(np.stack([i["terminal_observation"] for i in infos]))
            break
    print(f"\n{run}: V(s) with the HVU-Q feature set to q (mean over defenders); actual Q_0 in brackets")
    qs = (0.0, 0.25, 0.5, 0.75, 1.0)
    print("| state | " + " | ".join(f"q={q}" for q in qs) + " | dV/dq |")
    print("|---|" + "---|" * (len(qs) + 1))
    for label, k in (("t=30 s", 60), ("t=40 s", 80), ("t=50 s", 100), ("t=59.5 s", 119), ("t_f (terminal obs)", 120)):
        o = torch.as_tensor(obs_hist[k])
        vals = []
        for q in qs:
            x = o.clone()
            x[:, 7] = q
            with torch.no_grad():
                vals.append(pol.predict_values(x).mean().item())
        slope = np.polyfit(qs, vals, 1)[0]
        print(f"| {label} [{obs_hist[k][0, 7]:.2f}] | " + " | ".join(f"{v:+.3f}" for v in vals) + f" | {slope:+.3f} |")
