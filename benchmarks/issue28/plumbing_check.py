"""Does SB3's PPO optimise what the environment does? One rollout, every slot, asserted (issue 28).

Builds the training environment and PPO model of a config exactly as ``swarm train`` does
(:func:`train.trainers.sb3._make_env`, :func:`train.trainers.sb3.build_model`), records what the
raw :class:`~swarm_env.envs.vec_env.HVUDefenseVecEnv` receives and returns at every decision of one
rollout, and checks against SB3's rollout buffer, slot by slot:

1. the action applied to defender k of engagement b is ``clip(clip(a_buffer) + u_base / u_max)``
   (SB3 clips the sampled residual to the Box, the residual wrapper adds the base once and clips
   the sum), and the simulator's velocity change of every living defender is that action x u_max;
2. the buffer's log-probability is the policy's log-density of the buffer's (unclipped) action;
3. the observation in the buffer at t + 1 of slot i is the next observation of the same defender
   (the env's row i, and the critic row's one-hot id is i mod M);
4. the buffer's reward of a living slot is the engagement's team reward, with gamma x
   V(terminal observation) added exactly when the end is a truncation (t_f);
5. after a defender's death its slot is not done before the engagement ends and still receives
   the team reward (before the fix of issue 28 the slot was done at the death and received 0
   afterwards: a defender that died escaped the HVU's later losses; check 5 printed how much);
6. (printed) the discounted return-to-go a living defender's slot is credited with, for defenders
   that go on to die and for those that survive, under the old slot rule and the team's.

    python benchmarks/issue28/plumbing_check.py [--config ppo_mappo_small] [--n-envs 4] [--n-steps 240]

Prints one line per check and exits non-zero on the first check that fails.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="ppo_mappo_small")
    ap.add_argument("--n-envs", type=int, default=4)
    ap.add_argument("--n-steps", type=int, default=240, help="decisions in the rollout (240: two t_f episodes)")
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (as swarm train --set)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from train.config import load_train_config
    from train.trainers.sb3 import ResidualVecEnv, _find, _make_env, build_model

    sets = [f"n_envs={args.n_envs}", f"algo_kwargs.n_steps={args.n_steps}",
            f"algo_kwargs.batch_size={args.n_envs * args.n_steps}", *args.set]
    cfg = load_train_config(args.config, sets)
    venv = _make_env(cfg)
    model = build_model(cfg, venv, None)
    raw = venv
    while hasattr(raw, "venv"):
        raw = raw.venv
    residual = _find(venv, ResidualVecEnv)
    sim = raw.simulator
    m, u_max, dt = raw.n_defenders, sim.scenario.defender_max_accel, sim.scenario.dt
    rec: list[dict] = []
    orig_async, orig_wait = raw.step_async, raw.step_wait
    orig_base = residual.base_actions if residual is not None else None
    last_base: list[np.ndarray] = []

    def base_actions():
        b = orig_base()
        last_base.append(b.copy())
        return b

    def step_async(actions):
        st = sim.state
        rec.append({"applied": np.asarray(actions, np.float64).copy(), "vel0": st.defender_vel.clone(),
                    "alive0": st.defender_alive.clone(), "hvu_log_q0": st.hvu_log_q.clone(),
                    "hvu_q0": st.hvu_q.clone(), "base": last_base[-1] if last_base else None})
        orig_async(actions)

    def step_wait():
        obs, rew, done, info = orig_wait()
        r = rec[-1]
        r.update(obs=obs.copy(), rew=rew.copy(), done=done.copy(), info=info)
        return obs, rew, done, info

    if residual is not None:
        residual.base_actions = base_actions
    raw.step_async, raw.step_wait = step_async, step_wait
    # the team reward of each decision, read at the core (before any slot masking)
    core_decide = raw._core.decide

    def decide(a, view="defenders"):
        res = core_decide(a, view=view)
        rec[-1]["team_reward"] = res.reward.numpy().copy()
        rec[-1]["ended"] = res.ended.numpy().copy()
        rec[-1]["truncated"] = res.truncated.numpy().copy()
        rec[-1]["died"] = res.died.numpy().copy()
        rec[-1]["vel1_pre_reset"] = res.after.defender_vel.clone()
        rec[-1]["n_phys"] = int(res.after.step.max() - res.before.step.max()) if not res.ended.any() else None
        return res

    raw._core.decide = decide
    # one rollout exactly as learn() collects it, without the update that follows it
    from stable_baselines3.common.callbacks import CallbackList

    _, callback = model._setup_learn(args.n_envs * args.n_steps * m, CallbackList([]))
    callback.on_training_start(locals(), globals())
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)
    buf = model.rollout_buffer
    snap = dict(obs=buf.observations, act=buf.actions, rew=buf.rewards, logp=buf.log_probs)
    T = args.n_steps
    assert len(rec) >= T, (len(rec), T)
    rec = rec[:T]
    obs_b, act_b, rew_b, logp_b = snap["obs"], snap["act"], snap["rew"], snap["logp"]
    gamma = model.gamma
    failures = 0

    def check(name: str, ok: bool, detail: str = "") -> None:
        nonlocal failures
        print(f"{'PASS' if ok else 'FAIL'}  {name}{(': ' + detail) if detail else ''}")
        failures += 0 if ok else 1

    # 1. the applied action
    err_act = 0.0
    err_vel = 0.0
    for t, r in enumerate(rec):
        a = np.clip(act_b[t], -1, 1)
        want = a if r["base"] is None else np.clip(a + r["base"], -1, 1)
        err_act = max(err_act, float(np.abs(want - r["applied"]).max()))
        if r["n_phys"]:
            alive = (r["alive0"] & torch.as_tensor(~r["died"])).reshape(-1).numpy()
            dv = (r["vel1_pre_reset"] - r["vel0"]).reshape(-1, 3).numpy()[alive]
            u = np.clip(r["applied"], -1, 1)[alive] * u_max * r["n_phys"] * dt
            if sim.scenario.defender_max_speed is None:
                err_vel = max(err_vel, float(np.abs(dv - u).max()) if len(u) else 0.0)
    check("1a buffer action -> applied action = clip(clip(a) + base)", err_act < 1e-5, f"max err {err_act:.2e}")
    check("1b simulator velocity change = applied action x u_max x decision time", err_vel < 1e-4,
          f"max err {err_vel:.2e}")
    # 2. log-probabilities of the unclipped action
    with torch.no_grad():
        o = torch.as_tensor(obs_b.reshape(-1, obs_b.shape[-1]))
        _, lp, _ = model.policy.evaluate_actions(o, torch.as_tensor(act_b.reshape(-1, act_b.shape[-1])))
    err_lp = float(np.abs(lp.numpy() - logp_b.reshape(-1)).max())
    clipped = float(np.mean(np.abs(act_b) > 1))
    check("2 buffer log-prob = log-density of the buffer's (unclipped) action", err_lp < 1e-4,
          f"max err {err_lp:.2e}; {clipped:.1%} of the sampled action components lie outside [-1, 1]")
    # 3. observation continuity and slot identity
    err_obs = 0.0
    id_ok = True
    for t in range(T - 1):
        err_obs = max(err_obs, float(np.abs(obs_b[t + 1] - rec[t]["obs"]).max()))
    if cfg.policy.critic_policy:
        ids = obs_b[..., -m:]
        living = ids.sum(-1) > 0
        want = np.tile(np.eye(m, dtype=np.float32), (args.n_envs, 1))
        id_ok = bool(np.all((ids == want[None]) | ~living[..., None]))
    check("3a buffer obs at t+1 = the env's next observation of the same slot", err_obs == 0.0, f"max err {err_obs:.2e}")
    check("3b critic row id of slot i is defender i mod M", id_ok)
    # 4. rewards per slot
    err_r = 0.0
    boot = 0
    for t, r in enumerate(rec):
        team = np.repeat(r["team_reward"], m)
        acting = r["alive0"].reshape(-1).numpy() if sim.mode in ("P0", "P3") else np.ones(args.n_envs * m, bool)
        want = team.astype(np.float32)[acting]
        got = rew_b[t].copy()
        for i in np.flatnonzero(r["done"]):
            if r["info"][i].get("TimeLimit.truncated"):
                boot += 1
                with torch.no_grad():
                    v = model.policy.predict_values(torch.as_tensor(r["info"][i]["terminal_observation"][None]))
                got[i] -= gamma * float(v)
        err_r = max(err_r, float(np.abs(got[acting] - want).max()))
    check("4 buffer reward of a living defender = team reward (+ gamma V(terminal) at t_f only)", err_r < 1e-5,
          f"max err {err_r:.2e} over {boot} truncations")
    # 5. what a slot misses after its death
    missed = []
    dead_since = np.full(args.n_envs * m, -1)
    early_done = 0
    for t, r in enumerate(rec):
        acting = r["alive0"].reshape(-1).numpy()
        team = np.repeat(r["team_reward"], m)
        ended = np.repeat(r["ended"], m)
        early_done += int((r["done"] & ~ended).sum())  # a slot done while its engagement goes on
        for i in np.flatnonzero(~acting & (dead_since >= 0)):
            missed.append((i, team[i], rew_b[t][i] if not r["done"][i] else r["rew"][i]))
        dead_since[r["died"].reshape(-1)] = t
        dead_since[ended] = -1
    miss = np.array([x[1] for x in missed]) if missed else np.zeros(0)
    got = np.array([x[2] for x in missed]) if missed else np.zeros(0)
    deaths = int(sum(int(r["died"].sum()) for r in rec))
    print(f"INFO  {deaths} defender deaths in the rollout; {len(missed)} slot-decisions after a death before the "
          f"engagement ended: team reward there {miss.sum():+.3f} in total (mean {miss.mean() if len(miss) else 0:+.4f}), "
          f"credited to the dead slots {got.sum():+.3f}")
    check("5a no slot is done before its engagement ends (a death does not end the slot's episode)", early_done == 0,
          f"{early_done} slots done at a death")
    check("5b a dead defender's slot is credited with the team reward until its engagement ends",
          bool(np.allclose(miss, got, atol=1e-6)),
          "the slot's return stops at its death (a defender that dies escapes the HVU's later losses)"
          if not np.allclose(miss, got, atol=1e-6) else "")
    # 6. the incentive: the discounted return-to-go credited to a living defender's slot, split by
    # whether that defender dies before its engagement ends, under the slot rule before the fix
    # (the team reward while the defender lives) and the team's (the rule now)
    B = args.n_envs
    team_r = np.stack([r["team_reward"] for r in rec])            # (T, B)
    alive = np.stack([r["alive0"].numpy() for r in rec])           # (T, B, M) alive at the decision
    ended = np.stack([r["ended"] for r in rec])                    # (T, B)
    g_team = np.zeros((T, B))
    g_old = np.zeros((T, B, m))
    complete = np.zeros((T, B), bool)                              # the engagement ends inside the rollout
    dies = np.zeros((T, B, m), bool)                               # dies before its engagement ends
    nxt_t, nxt_o, fin, dd = np.zeros(B), np.zeros((B, m)), np.zeros(B, bool), np.zeros((B, m), bool)
    for t in range(T - 1, -1, -1):
        died_t = np.asarray(rec[t]["died"], bool)
        e = ended[t]
        nxt_t = np.where(e, 0.0, nxt_t)
        nxt_o = np.where(e[:, None], 0.0, nxt_o)
        fin = np.where(e, True, fin)
        dd = np.where(e[:, None], False, dd) | died_t
        g_team[t] = team_r[t] + gamma * nxt_t
        g_old[t] = np.where(alive[t], team_r[t][:, None] + gamma * nxt_o, 0.0)
        complete[t], dies[t] = fin, dd
        nxt_t, nxt_o = g_team[t], g_old[t]
    use = alive & complete[..., None]
    gt = np.broadcast_to(g_team[..., None], use.shape)
    for name, g in (("slot rule before the fix (team reward while alive)", g_old), ("team return (the rule now)", gt)):
        a, b_ = g[use & dies], g[use & ~dies]
        print(f"INFO  discounted return-to-go, {name}: defenders that will die {a.mean():+.3f} (n={a.size}), "
              f"that survive {b_.mean():+.3f} (n={b_.size})")
    del lp
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
