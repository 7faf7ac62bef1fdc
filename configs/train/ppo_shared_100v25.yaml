# PPO shared policy on the paper's 100 v 25 scenario; trained in P2, evaluated in P0.
# Each VecEnv step is 16 engagements x 25 defenders = 400 samples; budget hours, not minutes.
name: ppo_shared_100v25
scenario: paper_100v25
layout: shared
algo: ppo
algo_kwargs:
  learning_rate: 1e-4
  n_steps: 32              # 32 x 400 = 12,800 samples per update
  batch_size: 1600
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.95
policy:
  residual: greedy        # residual policy learning: action = greedy pursuit + policy (see README)
  net_arch: [128, 128]
  activation: tanh
  log_std_init: -2.0      # small exploration noise: random accelerations scatter defenders away from the fight
env:
  mode: P0                # trained on what is evaluated (P2-trained PPO drifted away from the fight in our runs)
  shaping_attackers: 0.005
n_envs: 16
total_timesteps: 2e6
seed: 0
normalize: {obs: false, reward: false}   # observations are built at order one; VecNormalize blows up near-constant Q features
eval: {freq: 4e5, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 2e5, keep: 3}
torch_threads: 1   # robust on a loaded 2-core machine (intra-op threads stall when a core is busy)
