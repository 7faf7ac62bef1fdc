# PPO with a centralised critic (MAPPO's recipe, issue 28) on small_20v5, in P0 with the dense,
# unbiased reward: per-defender actors (the shared layout, each defender its own observation) and one
# value function on the global state + the defender's id, value normalisation, small clip / epochs.
# Residual on greedy pursuit (the untrained policy is exactly greedy). The defenders of layout seed 0
# face 256 training attacker layouts (never the held-out ones), the deployment the held-out
# comparison evaluates. The HVU reward is the change of its conditional survival along the realised
# path (reward: conditional_survival): no coin flip, the same mean.
# `python -m train.cli train --config ppo_mappo_small --out runs/ppo_mappo_small`
name: ppo_mappo_small
scenario: small_20v5
layout: shared
algo: ppo
algo_kwargs:
  learning_rate: 3e-4
  n_steps: 32              # 32 decisions x 64 engagements x 5 defenders = 10,240 samples per update
  batch_size: 2048
  n_epochs: 5
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
policy:
  residual: greedy
  critic: central
  value_norm: true
  net_arch: [128, 128]
  activation: tanh
  log_std_init: -2.0
env:
  mode: P0
  reward: conditional_survival
  layout_seed: 0
  attacker_layouts: 256
  k_attackers: 8
  k_defenders: 4
n_envs: 64
total_timesteps: 1e6
seed: 0
normalize: {obs: false, reward: false}
eval: {freq: 2e5, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1e5, keep: 3}
torch_threads: 1
