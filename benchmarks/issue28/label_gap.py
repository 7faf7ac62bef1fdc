"""How different are a teacher's labels on the raw state and on the policy's view? (issue 28, defect 2)

With a conditional P0 reward the simulator draws the HVU's loss but the policy's observation shows the
HVU alive. Greedy pursuit acts (so HVUs are lost) on 32 training attacker layouts against layout 0's
defenders; the DAgger student labels every living defender's decision on the raw state (``hvu_q = 0``
after the loss: what TeacherLabels / pretrain saw before the fix) and on the policy's view.

    python benchmarks/issue28/label_gap.py   # needs runs/dagger_mpc_early_small (docs/learning.md)
"""

from __future__ import annotations

import numpy as np
import torch


def main() -> None:
    torch.set_num_threads(1)
    from agents import resolve_controller
    from swarm_env.envs.episode import policy_view
    from swarm_env.envs.vec_env import HVUDefenseVecEnv
    from train.trainers.sb3 import AtEachStep

    venv = HVUDefenseVecEnv(32, mode="P0", reward="conditional_survival", seed=0, layout_seed=0,
                            attacker_layouts=list(range(32)))
    sim = venv.simulator
    student = AtEachStep(resolve_controller("runs/dagger_mpc_early_small/policy.pt", sim.scenario))
    greedy = resolve_controller("greedy", sim.scenario)
    venv.reset()
    student.reset(sim)
    u_max = sim.scenario.defender_max_accel
    gaps, gaps_alive, dead_frac = [], [], []
    for _ in range(venv.config.n_decisions):
        s = sim.state
        with torch.no_grad():
            a_view = (student(policy_view(s, True)) / u_max).clamp(-1, 1)
            a_raw = (student(s) / u_max).clamp(-1, 1)
        hd, live = ~s.hvu_alive, s.defender_alive
        d = ((a_view - a_raw) ** 2).sum(-1)
        if hd.any():
            gaps.append(float(d[hd][live[hd]].mean()))
        gaps_alive.append(float(d[~hd][live[~hd]].mean()) if (~hd).any() else 0.0)
        dead_frac.append(float((hd[:, None] & live).sum() / live.sum().clamp(min=1)))
        venv.step((greedy(s) / u_max).clamp(-1, 1).reshape(-1, 3).float().numpy())  # greedy acts: HVU losses
    print(f"living slot-decisions with the HVU destroyed in the simulator: {np.mean(dead_frac):.1%}; "
          f"squared label gap (sum over 3 axes) there {np.mean(gaps):.4f}, where the HVU lives {np.mean(gaps_alive):.2e}")


if __name__ == "__main__":
    main()
