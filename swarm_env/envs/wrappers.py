"""PettingZoo wrappers for learners that assume a fixed set of agents per episode.

:class:`KeepDeadDefenders` is death masking (SuperSuit's ``black_death``, done here so that users of
AgileRL, whose IPPO feeds the NaN placeholders of departed agents into its loss, and of any learner
with fixed-size per-agent buffers, need nothing beyond this package): a destroyed defender stays in
``agents`` until the episode ends, observes zeros, receives the team reward (the reward every living
defender receives), and its actions are dropped; at the end every agent is terminated or truncated
as the environment says (the dead: terminated). The team reward, not 0: with 0 a defender's return
stops at its death, so dying escapes the HVU's later losses and a learner is paid to lose
defenders (issue 28; the SB3 VecEnv's slots follow the same rule).
The simulation is unchanged: the defender is dead in the simulator all the same.

    from swarm_env import parallel_env
    from swarm_env.envs.wrappers import KeepDeadDefenders
    env = KeepDeadDefenders(parallel_env(mode="P0"))
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

__all__ = ["KeepDeadDefenders"]


class KeepDeadDefenders(BaseParallelWrapper):
    """Keep destroyed defenders in ``agents`` until the episode ends (module docstring)."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.agents: list[str] = []

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.env.agents)
        return obs, infos

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:  # PettingZoo's convention for a step after the end
            return {}, {}, {}, {}, {}
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"actions for agents not in this episode: {unknown}; agents are {self.agents}")
        live = self.env.agents
        obs, rew, term, trunc, infos = self.env.step({a: actions[a] for a in live if a in actions})
        over = not self.env.agents
        out_obs = {a: obs[a] if a in obs else np.zeros(self.observation_space(a).shape, np.float32)
                   for a in self.agents}
        team = float(next(iter(rew.values()), 0.0))  # one team reward, the same for every living defender
        out_rew = dict.fromkeys(self.agents, team)
        # a death mid-episode is not reported; at the end the dead are terminated, the others as the env says
        out_term = {a: over and bool(term.get(a, True)) for a in self.agents}
        out_trunc = {a: over and bool(trunc.get(a, False)) and not out_term[a] for a in self.agents}
        out_infos = {a: infos.get(a, {}) for a in self.agents}
        if over:
            self.agents = []
        return out_obs, out_rew, out_term, out_trunc, out_infos
