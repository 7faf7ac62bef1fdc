# SAC, one policy shared by all defenders (batched VecEnv), on small_20v5; trained in P2.
name: sac_shared_small
scenario: small_20v5
layout: shared
algo: sac
algo_kwargs:
  learning_rate: 3e-4
  buffer_size: 300000
  learning_starts: 5000
  batch_size: 512
  train_freq: 1            # one update round per VecEnv step (= 16 engagements x 5 defenders samples)
  gradient_steps: 4
  gamma: 0.99
  tau: 0.01
policy:
  residual: greedy        # residual policy learning: action = greedy pursuit + policy (see README)
  net_arch: [128, 128]
  activation: relu
env:
  mode: P0                # trained on what is evaluated (P2-trained PPO drifted away from the fight in our runs)
  shaping_attackers: 0.05
n_envs: 16
total_timesteps: 4e5
seed: 0
normalize: {obs: false, reward: false}   # observations are built at order one; VecNormalize blows up near-constant Q features
eval: {freq: 1e5, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1e5, keep: 2}
torch_threads: 1   # robust on a loaded 2-core machine (intra-op threads stall when a core is busy)
