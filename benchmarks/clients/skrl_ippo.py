"""skrl 2.1 IPPO on swarm_env's PettingZoo ParallelEnv in P0, where defenders die mid-episode.

Run in its own venv (``make client-venvs`` builds ``.venv-skrl``; see docs/rl-libraries.md), not by
the test suite::

    OMP_NUM_THREADS=1 .venv-skrl/bin/python benchmarks/clients/skrl_ippo.py --timesteps 2000

skrl's IPPO acts and records a transition for every agent in ``possible_agents`` at every step
(``observations[uid]``, ``rewards[uid]``), so an agent that left ``agents`` (a destroyed defender)
makes it fail with ``KeyError: 'defender_1'``. With ``parallel_env(..., keep_dead=True)`` every defender stays
in ``agents`` to the episode's end (death masking: zeros observed, reward 0, actions dropped) and
skrl's IPPO trains through the deaths. The script:

skrl's ``SequentialTrainer`` with IPPO (a Gaussian policy and a value network per defender) for
``--timesteps`` environment steps, counting the episodes and the deaths seen, then checking the
weights finite and moved; ``--deaths drop`` on the plain env (reports what skrl raises at the first
death), ``--deaths keep`` with ``keep_dead=True``, ``both`` (the default) one after the other.

Prints one JSON line with the results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch
import torch.nn as nn
from skrl.envs.wrappers.torch import wrap_env
from skrl.memories.torch import RandomMemory
from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
from skrl.multi_agents.torch.ippo import IPPO, IPPO_CFG
from skrl.trainers.torch import SequentialTrainer

import swarm_env

_TMP = tempfile.mkdtemp(prefix="skrl-ippo-")

# small_20v5 in P0 with a close, lethal fight (the settings of tests/integrations and agilerl_ippo.py):
# defenders are destroyed within a few decisions
LETHAL = dict(scenario="small_20v5", mode="P0", t_final=10.0, lambda_a=3.0, lambda_d=1.0, attacker_distance=14.0)


class Policy(GaussianMixin, Model):
    def __init__(self, observation_space, action_space, device):
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
        GaussianMixin.__init__(self, clip_actions=True)
        self.net = nn.Sequential(nn.Linear(self.num_observations, 64), nn.Tanh(), nn.Linear(64, self.num_actions))
        self.log_std = nn.Parameter(torch.full((self.num_actions,), -1.0))

    def compute(self, inputs, role=""):
        return torch.tanh(self.net(inputs["observations"])), {"log_std": self.log_std}


class Value(DeterministicMixin, Model):
    def __init__(self, observation_space, action_space, device):
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
        DeterministicMixin.__init__(self)
        self.net = nn.Sequential(nn.Linear(self.num_observations, 64), nn.Tanh(), nn.Linear(64, 1))

    def compute(self, inputs, role=""):
        return self.net(inputs["observations"]), {}


class Counting:
    """The ParallelEnv with counters of episodes and of defenders destroyed (read off its infos)."""

    def __init__(self, env):
        self.env, self.episodes, self.deaths = env, 0, 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, *args, **kwargs):
        self.episodes += 1
        return self.env.reset(*args, **kwargs)

    def step(self, actions):
        before = len(self.env.unwrapped.agents)  # the live defenders (keep_dead keeps the dead in .agents)
        out = self.env.step(actions)
        if self.env.agents:  # mid-episode: whoever left the inner env's agents was destroyed
            self.deaths += before - len(self.env.unwrapped.agents)
        return out


def train_run(timesteps: int, keep_dead: bool) -> dict:
    raw = Counting(swarm_env.parallel_env(**LETHAL, keep_dead=keep_dead))
    env = wrap_env(raw, wrapper="pettingzoo")
    device = env.device
    models, memories = {}, {}
    for a in env.possible_agents:
        models[a] = {"policy": Policy(env.observation_space(a), env.action_space(a), device),
                     "value": Value(env.observation_space(a), env.action_space(a), device)}
        memories[a] = RandomMemory(memory_size=64, num_envs=env.num_envs, device=device)
    cfg = IPPO_CFG(rollouts=64, learning_epochs=2, mini_batches=2, learning_rate=3e-4)
    # no TensorBoard files or checkpoints (skrl writes them under ./runs by default)
    cfg.experiment.directory, cfg.experiment.write_interval, cfg.experiment.checkpoint_interval = _TMP, 0, 0
    # skrl 2.1.1's expand() takes an empty dict default (the *_kwargs fields) for a per-agent dict with
    # missing keys and raises "Specified keys (set()) do not match possible agents": give each agent one
    for field in dataclasses.fields(cfg):
        if getattr(cfg, field.name) == {}:
            setattr(cfg, field.name, {a: {} for a in env.possible_agents})
    agent = IPPO(possible_agents=env.possible_agents, models=models, memories=memories,
                 observation_spaces={a: env.observation_space(a) for a in env.possible_agents},
                 state_spaces=env.state_spaces,
                 action_spaces={a: env.action_space(a) for a in env.possible_agents}, device=device, cfg=cfg)
    before = {a: [p.detach().clone() for p in models[a]["policy"].parameters()] for a in env.possible_agents}
    trainer = SequentialTrainer(env=env, agents=agent, cfg={"timesteps": timesteps, "headless": True,
                                                            "disable_progressbar": True})
    t0 = time.perf_counter()
    try:
        trainer.train()
    except Exception as exc:  # without keep_dead: skrl indexes a departed agent
        return {"deaths": "drop", "error": f"{type(exc).__name__}: {exc}", "after_s": round(time.perf_counter() - t0, 1),
                "episodes": raw.episodes, "defenders_destroyed_seen": raw.deaths}
    seconds = time.perf_counter() - t0
    finite = all(torch.isfinite(p).all() for a in env.possible_agents for p in models[a]["policy"].parameters())
    moved = any(not torch.equal(p, q) for a in env.possible_agents
                for p, q in zip(models[a]["policy"].parameters(), before[a], strict=True))
    return {"deaths": "keep" if keep_dead else "drop", "timesteps": timesteps, "seconds": round(seconds, 1), "episodes": raw.episodes,
            "defenders_destroyed_seen": raw.deaths, "weights_finite": bool(finite), "weights_moved": bool(moved)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--deaths", choices=["keep", "drop", "both"], default="both")
    ap.add_argument("--timesteps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    out = []
    if args.deaths in ("drop", "both"):
        out.append(train_run(args.timesteps, keep_dead=False))
    if args.deaths in ("keep", "both"):
        out.append(train_run(args.timesteps, keep_dead=True))
    print(json.dumps(out))
    shutil.rmtree(_TMP, ignore_errors=True)


if __name__ == "__main__":
    main()
