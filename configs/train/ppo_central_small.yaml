# PPO with one centralised controller for all defenders (global state in, M x 3 actions out),
# through the batched VecEnv's centralised layout, on small_20v5; trained in P2, evaluated in P0.
name: ppo_central_small
scenario: small_20v5
layout: centralised
algo: ppo
algo_kwargs:
  learning_rate: 1e-4
  n_steps: 64              # 64 decisions x 64 engagements = 4,096 samples per update
  batch_size: 512
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
policy:
  residual: greedy        # residual policy learning: action = greedy pursuit + policy (see README)
  net_arch: [256, 256]
  activation: tanh
  log_std_init: -2.0      # small exploration noise: random accelerations scatter defenders away from the fight
env:
  mode: P0                # trained on what is evaluated (P2-trained PPO drifted away from the fight in our runs)
  shaping_attackers: 0.05
n_envs: 64
total_timesteps: 6e5
seed: 0
normalize: {obs: false, reward: false}   # observations are built at order one; VecNormalize blows up near-constant Q features
eval: {freq: 2e5, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1e5, keep: 3}
torch_threads: 1   # robust on a loaded 2-core machine (intra-op threads stall when a core is busy)
