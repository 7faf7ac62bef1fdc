"""`swarm train` with the VecEnv's engagements de-synchronised at the start (a P2 experiment).

In P2 nothing terminates early, so all engagements of the VecEnv reset together and stay in
phase for the whole run: every PPO rollout of n_steps decisions covers the same phase of the
episode in all engagements. This patch spreads them once, at the first reset: engagement b is
advanced to decision phase_b = b * H // B (H decisions per episode, B engagements) by running
the residual's base (greedy, the policy's untrained action) for H - 1 warm-up decisions that
SB3 and VecMonitor never see, and resetting engagement b at the warm-up decision H - 1 - phase_b.
After that the auto-resets at t_f keep them spread (every episode has the same H decisions).
Only the first, partial episode of each engagement starts from a warm-up state; the
rest of training is the same as `swarm train`.

python benchmarks/ppo_p2_drift/train_desync.py train --config ppo_shared_small --set env.mode=P2 ...
(requires policy.residual; the run's layout must be "shared")
"""
import sys

import numpy as np
import torch

import train.trainers.sb3 as tr

_orig_reset = tr.ResidualVecEnv.reset


def reset(self):
    _orig_reset(self)
    raw = self.raw
    core = raw._core
    h = core.config.n_decisions
    b = raw.n_engagements
    phase = (torch.arange(b) * h) // b          # target decision of engagement b at the start
    w = h - 1
    s = w - phase                                 # warm-up decision after which engagement b resets
    for j in range(1, w + 1):
        raw.step_async(np.clip(self.base_actions(), -1.0, 1.0))
        raw.step_wait()
        ids = (s == j).nonzero().flatten()
        if ids.numel():
            raw._reset_core(env_ids=ids)
    got = core.decisions.clone()
    assert torch.equal(got, phase), (got, phase)
    print(f"desync: engagements at decisions {got.tolist()} of {h}", flush=True)
    raw._actions = None
    return raw._obs()


tr.ResidualVecEnv.reset = reset
_first = {"done": False}


_reset2 = tr.ResidualVecEnv.reset


def reset_once(self):
    # only the first reset (SB3's, at learn()) is spread; a later reset() would re-synchronise
    if _first["done"]:
        return _orig_reset(self)
    _first["done"] = True
    return _reset2(self)


tr.ResidualVecEnv.reset = reset_once

from train.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))
