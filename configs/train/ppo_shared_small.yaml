# PPO, one policy shared by all defenders (batched VecEnv), on small_20v5; trained and evaluated in P0.
# Budget: about 15 minutes on 2 CPU cores.
name: ppo_shared_small
scenario: small_20v5
layout: shared
algo: ppo
algo_kwargs:
  learning_rate: 1e-4
  n_steps: 32              # decisions per slot per rollout: 32 x 64 engagements x 5 defenders = 10,240 samples
  batch_size: 1024
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
policy:
  residual: greedy        # residual policy learning: action = greedy pursuit + policy (see README)
  net_arch: [128, 128]
  activation: tanh
  log_std_init: -2.0      # small exploration noise: random accelerations scatter defenders away from the fight
env:
  mode: P0                # trained on what is evaluated (P2-trained PPO drifted away from the fight in our runs)
  shaping_attackers: 0.05   # reward per attacker destroyed (the HVU counts 1)
  k_attackers: 8
  k_defenders: 4
n_envs: 64
total_timesteps: 1.5e6
seed: 0
normalize: {obs: false, reward: false}   # observations are built at order one; VecNormalize blows up near-constant Q features
eval: {freq: 2.5e5, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1e5, keep: 3}
torch_threads: 1   # robust on a loaded 2-core machine (intra-op threads stall when a core is busy)
