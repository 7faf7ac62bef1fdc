"""AgileRL 2.58 IPPO / MADDPG on swarm_env's PettingZoo ParallelEnv in P0 (defenders die mid-episode).

Run in its own venv (see docs/integrations.md), not by the test suite::

    OMP_NUM_THREADS=1 .venv-agilerl/bin/python benchmarks/clients/agilerl_ippo.py --algo ippo --steps 4096

Two parts:

1. ``episode``: one vectorised P0 episode (AgileRL's ``AsyncPettingZooVecEnv``, the policy's own
   ``get_action``) run until every copy has finished an episode with deaths in it. It checks
   AgileRL's convention for absent agents: the vector env fills the observation of an agent that
   has left ``agents`` with NaN, the policy turns that NaN observation into an all-NaN action,
   and the vector env drops all-NaN actions before calling ``env.step``. So the NaN actions are
   exactly the placeholders of dead defenders, and swarm_env never receives one.
2. ``train``: AgileRL's own trainer (``train_multi_agent_on_policy`` for IPPO,
   ``train_multi_agent_off_policy`` with a ``ReplayBuffer`` for MADDPG) for ``--steps``
   environment steps, a population of one, no evolution (no tournament, no mutation); then the
   weights are checked finite and moved.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

import swarm_env
from swarm_env.envs.wrappers import KeepDeadDefenders

# small_20v5 in P0 with a close, lethal fight: the attackers kill defenders within a few decisions,
# so defenders leave `agents` mid-episode (the same settings as tests/integrations' LETHAL)
LETHAL = dict(scenario="small_20v5", mode="P0", t_final=10.0, lambda_a=3.0, lambda_d=1.0, attacker_distance=14.0)


def make_env(**overrides):
    """The env factory each AgileRL worker process calls (module level: picklable)."""
    return swarm_env.parallel_env(**{**LETHAL, **overrides})


def make_env_keep_dead(**overrides):
    return KeepDeadDefenders(make_env(**overrides))


def make_agent(algo: str, vec_env, learn_step: int, batch_size: int):
    from agilerl.algorithms import IPPO, MADDPG

    ids = list(vec_env.agents)
    obs_spaces = [vec_env.single_observation_space(a) for a in ids]
    act_spaces = [vec_env.single_action_space(a) for a in ids]
    if algo == "ippo":
        # defender_0..4 share the prefix "defender": IPPO trains one shared policy for the group
        return IPPO(obs_spaces, act_spaces, agent_ids=ids, learn_step=learn_step, batch_size=batch_size,
                    lr=3e-4, update_epochs=2, device="cpu")
    # vect_noise_dim must be the number of copies (its default 1 breaks reset_action_noise at an episode end)
    return MADDPG(obs_spaces, act_spaces, agent_ids=ids, learn_step=learn_step, batch_size=batch_size,
                  vect_noise_dim=vec_env.num_envs, device="cpu")


ENV_FNS = {"keep-dead": make_env_keep_dead, "nan": make_env, "async": make_env}


def build(algo: str, deaths: str, num_envs: int, learn_step: int, batch_size: int):
    from agilerl.utils.utils import make_multi_agent_vect_envs
    from agilerl.wrappers.agent import AsyncAgentsWrapper

    env = make_multi_agent_vect_envs(ENV_FNS[deaths], num_envs=num_envs)
    agent = make_agent(algo, env, learn_step=learn_step, batch_size=batch_size)
    if deaths == "async":
        agent = AsyncAgentsWrapper(agent)
    return env, agent


def policy_actions(algo: str, agent, obs, info):
    ret = agent.get_action(obs=obs, infos=info)
    return ret[0]  # IPPO: (action, log_prob, entropy, value); MADDPG: (action, raw_action)


def _alive(info, agents, num_envs: int) -> np.ndarray:
    """defenders_alive per copy, read off the vectorised infos (-1 where no agent reported)."""
    alive = np.full(num_envs, -1)
    for a in agents:
        d = info.get(a) or {}
        if "defenders_alive" in d:
            mask = np.asarray(d.get("_defenders_alive", np.ones(num_envs, bool)))
            alive = np.where(mask & (alive < 0), np.asarray(d["defenders_alive"]), alive)
    return alive


def episode(algo: str, deaths: str, num_envs: int, seed: int) -> dict:
    """Step the vector env with the untrained policy until every copy has ended an episode."""
    env, agent = build(algo, deaths, num_envs, learn_step=64, batch_size=32)
    agent.set_training_mode(True)
    obs, info = env.reset(seed=seed)
    n = len(env.agents)
    ended = np.zeros(num_envs, dtype=bool)
    min_alive = np.full(num_envs, n)  # fewest defenders alive seen before the end of the first episode
    placeholder_actions = sent_for_absent = nan_for_present = steps = 0
    t0 = time.perf_counter()
    while not ended.all():
        obs_absent = {a: np.isnan(np.asarray(obs[a], dtype=float)).all(axis=-1) for a in env.agents}
        action = policy_actions(algo, agent, {a: np.array(o) for a, o in obs.items()}, info)
        for a in env.agents:
            act_absent = np.isnan(np.asarray(action[a], dtype=float)).all(axis=-1)
            placeholder_actions += int(act_absent.sum())
            nan_for_present += int((act_absent & ~obs_absent[a]).sum())  # would reach swarm_env as "missing"
            sent_for_absent += int((obs_absent[a] & ~act_absent).sum())  # reaches swarm_env, which ignores it
        obs, _rew, term, trunc, info = env.step(action)
        steps += 1
        done = np.stack([np.nan_to_num(np.asarray(term[a], dtype=float), nan=1.0)
                         + np.nan_to_num(np.asarray(trunc[a], dtype=float), nan=1.0) > 0 for a in env.agents])
        now_ended = done.all(0)
        alive = _alive(info, env.agents, num_envs)
        keep = ~ended & ~now_ended & (alive >= 0)
        min_alive[keep] = np.minimum(min_alive[keep], alive[keep])
        ended |= now_ended
        if steps > 400:
            raise RuntimeError("no episode end in 400 decisions")
    wall = time.perf_counter() - t0
    env.close()
    assert nan_for_present == 0, f"{nan_for_present} all-NaN actions for agents that were present"
    return {"part": "episode", "algo": algo, "deaths": deaths, "num_envs": num_envs, "decisions": steps,
            "fewest_defenders_alive_mid_episode": min_alive.tolist(), "nan_placeholder_actions": placeholder_actions,
            "actions_sent_for_absent_agents": sent_for_absent,
            "every_copy_ended": bool(ended.all()), "wall_s": round(wall, 2)}


def _flat_params(agent) -> torch.Tensor:
    agent = getattr(agent, "agent", agent)  # AsyncAgentsWrapper
    return torch.cat([p.detach().flatten().clone() for p in agent.actors.parameters()])


def train(algo: str, deaths: str, num_envs: int, steps: int, seed: int) -> dict:
    torch.manual_seed(seed)
    if algo == "ippo":
        from agilerl.training.train_multi_agent_on_policy import train_multi_agent_on_policy

        learn_step = 512  # decisions per rollout, all copies together
        env, agent = build(algo, deaths, num_envs, learn_step=learn_step, batch_size=128)
        before = _flat_params(agent)
        t0 = time.perf_counter()
        pop, fitnesses = train_multi_agent_on_policy(
            env, "hvu_defense_v0", "IPPO", [agent], sum_scores=True, max_steps=steps, evo_steps=learn_step * 2,
            eval_loop=1, verbose=False, tensorboard=False, wb=False)
    else:
        from agilerl.components.replay_buffer import ReplayBuffer
        from agilerl.training.train_multi_agent_off_policy import train_multi_agent_off_policy

        env, agent = build(algo, deaths, num_envs, learn_step=num_envs * 4, batch_size=128)
        before = _flat_params(agent)
        t0 = time.perf_counter()
        pop, fitnesses = train_multi_agent_off_policy(
            env, "hvu_defense_v0", "MADDPG", [agent], ReplayBuffer(max_size=20_000), sum_scores=True,
            max_steps=steps, evo_steps=1024, eval_loop=1, learning_delay=256, verbose=False,
            tensorboard=False, wb=False)
    wall = time.perf_counter() - t0
    env.close()
    after = _flat_params(pop[0])
    return {"part": "train", "algo": algo, "deaths": deaths, "num_envs": num_envs, "steps": int(np.ravel(pop[0].steps)[-1]),
            "wall_s": round(wall, 1), "weights_finite": bool(torch.isfinite(after).all()),
            "weights_moved": float((after - before).abs().max()),
            "fitness": [float(np.mean(f)) for f in fitnesses]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algo", choices=["ippo", "maddpg"], default="ippo")
    p.add_argument("--deaths", choices=list(ENV_FNS), default="keep-dead",
                   help="keep-dead: the KeepDeadDefenders wrapper (works); nan: AgileRL's NaN placeholders as they"
                        " are; async: AgileRL's AsyncAgentsWrapper")
    p.add_argument("--steps", type=int, default=4096, help="environment steps of training (all copies)")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-train", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(json.dumps(episode(args.algo, args.deaths, args.num_envs, args.seed)), flush=True)
    if not args.skip_train:
        res = train(args.algo, args.deaths, args.num_envs, args.steps, args.seed)
        print(json.dumps(res), flush=True)
        assert res["weights_finite"] and res["weights_moved"] > 0, res


if __name__ == "__main__":
    main()
