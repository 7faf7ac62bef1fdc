"""Critic probe: deterministic P2 episode of a run's final policy on layout 0 through the training VecEnv.
Prints V(s_t) vs the discounted Monte Carlo return-to-go G_t (no bootstrap, the finite-horizon truth),
per 10 s, and V(terminal observation at t_f) that SB3 adds (x gamma) to the last reward when TimeLimit.truncated."""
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
    kw = cfg.env_kwargs()
    venv = make_vec_env(n_envs=1, layout=cfg.layout, seed=0, layout_seed=0, **{k: v for k, v in kw.items() if k not in ("layout_seed", "attacker_layouts")})
    if cfg.policy.residual:
        venv = ResidualVecEnv(venv, cfg.policy.residual)
    obs = venv.reset()
    gamma = cfg.algo_kwargs.get("gamma", 0.99)
    obs_hist, R = [], []
    while True:
        with torch.no_grad():
            a, _ = pol.predict(obs, deterministic=True)
        obs_hist.append(obs)
        obs, r, d, infos = venv.step(a)
        R.append(r)
        if d.all():
            term = np.stack([i["terminal_observation"] for i in infos])
            trunc = [i["TimeLimit.truncated"] for i in infos]
            break
    obs_hist, R = np.stack(obs_hist), np.stack(R)  # (T, slots, obs), (T, slots)
    T = len(R)
    G = np.zeros_like(R)
    acc = np.zeros(R.shape[1])
    for t in reversed(range(T)):
        acc = R[t] + gamma * acc
        G[t] = acc
    with torch.no_grad():
        V = pol.predict_values(torch.as_tensor(obs_hist.reshape(T * obs_hist.shape[1], -1))).numpy().reshape(T, -1)
        VT = pol.predict_values(torch.as_tensor(term)).numpy().reshape(-1)
    print(f"\n{run}: T={T} decisions, truncated={trunc[0]}, sum reward={R[:, 0].sum():.4f}")
    print("| t (s) | reward sum next 10 s | G_t (MC) | V(s_t) |")
    for t in range(0, T, 20):
        print(f"| {t * 0.5:.0f} | {R[t:t + 20, 0].sum():+.4f} | {G[t].mean():+.4f} | {V[t].mean():+.4f} |")
    print(f"| 59.5 (last) | r={R[-1].mean():+.4f} | {G[-1].mean():+.4f} | {V[-1].mean():+.4f} |")
    print(f"V(terminal obs at t_f) = {VT.mean():+.4f} (per defender: {np.round(VT, 3)}); true value 0")
