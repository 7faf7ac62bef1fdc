# PPO fine-tuning from the DAgger student (issue 28 item 3), in P0 with the dense unbiased reward.
# The student first: `swarm optimize --scenario small_20v5 --mode P2 --order 12 --iters 20 --out
# runs/opt_small_early`, then `swarm train --config dagger_mpc_early_small --out runs/dagger_mpc_early_small`.
# The SB3 policy (per-defender actor, centralised critic) is initialised by behaviour cloning of the
# student's actions on the training layouts (pretrain:), evaluated at timestep 0 (the log's first
# row), and fine-tuned by PPO with a BC penalty to the student that decays to 0 over 400 k timesteps
# (anchor:); the run folder loads the final policy unless an earlier one (timestep 0 included) is
# better on paired validation draws (select:).
# Measured (docs/learning.md, 2e5 timesteps, seed 0): the clone is level with the student on 20 held-out
# layouts x 50 (0.887 vs 0.918, -0.031 [-0.067, +0.005]); PPO at these settings then collapses it to 0.000
# by 1e5 timesteps; model selection keeps timestep 0.
name: ppo_finetune_student_small
scenario: small_20v5
layout: shared
algo: ppo
algo_kwargs:
  learning_rate: 1e-4
  n_steps: 32
  batch_size: 2048
  n_epochs: 5
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.0
  max_grad_norm: 0.5
policy:
  critic: central
  value_norm: true
  net_arch: [256, 256]
  activation: tanh
  log_std_init: -2.5
pretrain: {controller: runs/dagger_mpc_early_small, decisions: 240, epochs: 30, batch_size: 1024, lr: 1e-3}
anchor: {controller: runs/dagger_mpc_early_small, coef: 1.0, decay_timesteps: 4e5, epochs: 1, batch_size: 2048}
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
select: {layouts: 32, runs: 16}
checkpoint: {freq: 2e5, keep: 6}
torch_threads: 1
