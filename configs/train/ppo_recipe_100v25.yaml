# PPO fine-tuning of greedy pursuit on paper_100v25 that does not degrade its base (issue 13, item 4).
# The shipped ppo_shared_100v25 (lr 1e-4, 5 epochs, log_std -2) made greedy worse (P0 1.000 -> 0.600
# at 1 M timesteps). Here: 10x smaller learning rate, 3 epochs, an early stop on the policy's KL
# (target_kl), smaller exploration noise, a short budget, and the best-model selection that includes
# the untrained policy (a residual policy is evaluated at timestep 0, train/training.py), so the kept
# best_policy.pt is the base unless a later checkpoint scores higher. Measured: docs/ppo_p2_drift.md.
name: ppo_recipe_100v25
scenario: paper_100v25
layout: shared
algo: ppo
algo_kwargs:
  learning_rate: 1e-5
  n_steps: 32              # 32 x 16 engagements x 25 defenders = 12,800 samples per update
  batch_size: 1600
  n_epochs: 3
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.1
  target_kl: 0.01
policy:
  residual: greedy        # residual policy learning: action = greedy pursuit + policy (see README)
  net_arch: [128, 128]
  activation: tanh
  log_std_init: -3.0      # exploration noise 0.05 u_max
env:
  mode: P0                # trained on what is evaluated
  shaping_attackers: 0.005
n_envs: 16
total_timesteps: 4e5
seed: 0
normalize: {obs: false, reward: false}   # observations are built at order one; VecNormalize blows up near-constant Q features
eval: {freq: 2e5, episodes: 50, mode: P0, layout_seed: 0}
checkpoint: {freq: 2e5, keep: 3}
torch_threads: 1   # robust on a loaded 2-core machine (intra-op threads stall when a core is busy)
