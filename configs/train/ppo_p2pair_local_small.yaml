# The P2-degradation run pair (issue 28 item 4): ppo_shared_small in P2 (the setting of
# docs/ppo_p2_drift.md, where the residual PPO on greedy degrades its base 0.504 -> 0.087 in 1.5 M
# timesteps), with the value function the only difference between the pair:
# ppo_p2pair_local_small (critic: local, the defender's own observation) and
# ppo_p2pair_central_small (critic: central, the global state + the defender's id). Both use the
# same critic_state VecEnv rows (the local critic reads only the first obs_dim columns), value
# normalisation, seed, budget and evaluation, and select on paired validation draws.
# 
name: ppo_p2pair_local_small
scenario: small_20v5
layout: shared
algo: ppo
algo_kwargs:
  learning_rate: 1e-4
  n_steps: 32
  batch_size: 1024
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
policy:
  residual: greedy
  critic: local
  value_norm: true
  net_arch: [128, 128]
  activation: tanh
  log_std_init: -2.0
env:
  mode: P2
  shaping_attackers: 0.05
  k_attackers: 8
  k_defenders: 4
n_envs: 64
total_timesteps: 1.5e6
seed: 0
normalize: {obs: false, reward: false}
eval: {freq: 2.5e5, episodes: 100, mode: P0, layout_seed: 0}
select: {layouts: 32, runs: 16}
checkpoint: {freq: 2.5e5, keep: 6}
torch_threads: 1
