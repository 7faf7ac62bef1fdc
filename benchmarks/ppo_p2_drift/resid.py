"""Residual statistics per checkpoint along a deterministic P2 episode (layout 0):
|mu| (policy mean, pre-clip, per axis, mean abs), frac of axes where the base is saturated (|u_base|>=0.999),
mean |mu| on saturated vs unsaturated axes, and the 'hidden' part: |mu| lost to the clip, mean over axes."""
import sys
from pathlib import Path

import numpy as np
import torch

from agents.policy import load_policy_file, read_run_config
from swarm_env.envs.vec_env import make_vec_env
from train.runs import read_state_file
from train.trainers.sb3 import ResidualVecEnv

torch.set_num_threads(1)
for run in sys.argv[1:]:
    _, folder, cfg = read_run_config(run)
    pol = load_policy_file(Path(folder) / "policy.pt", cfg)
    kw = {k: v for k, v in cfg.env_kwargs().items() if k not in ("layout_seed", "attacker_layouts")}
    print(f"\n{run}")
    print("| timesteps | mean abs mu | base saturated | abs mu, base saturated axes | abs mu, other axes | clipped away | mu·sign(base) sat. |")
    print("|---|---|---|---|---|---|---|")
    for f in sorted((Path(folder) / "checkpoints").glob("ckpt_*_state.pt")):
        data = read_state_file(f)
        pol.load_state_dict(data["params"]["policy"])
        venv = ResidualVecEnv(make_vec_env(n_envs=1, layout=cfg.layout, seed=0, layout_seed=0, **kw), cfg.policy.residual)
        obs = venv.reset()
        MU, B = [], []
        while True:
            with torch.no_grad():
                mu = pol.get_distribution(torch.as_tensor(obs)).distribution.mean.numpy()
            base = venv.base_actions()
            MU.append(mu)
            B.append(base)
            obs, r, d, infos = venv.step(np.clip(mu, -1, 1))
            if d.all():
                break
        MU, B = np.concatenate(MU).reshape(-1), np.concatenate(B).reshape(-1)
        sat = np.abs(B) >= 0.999
        applied = np.clip(np.clip(MU, -1, 1) + B, -1, 1) - B
        hidden = np.abs(MU - applied).mean()
        print(f"| {data['num_timesteps']:,} | {np.abs(MU).mean():.3f} | {sat.mean():.2f} | {np.abs(MU[sat]).mean():.3f} | "
              f"{np.abs(MU[~sat]).mean():.3f} | {hidden:.3f} | {(MU[sat] * np.sign(B[sat])).mean():+.3f} |")
