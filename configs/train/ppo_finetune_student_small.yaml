# PPO fine-tuning from the DAgger student (issue 28 item 3), in P0 with the dense unbiased reward.
# The student first: `swarm optimize --scenario small_20v5 --mode P2 --order 12 --iters 20 --out
# runs/opt_small_early`, then `swarm train --config dagger_mpc_early_small --out runs/dagger_mpc_early_small`.
# The SB3 policy (per-defender actor, centralised critic) is initialised by behaviour cloning of the
# student's actions on the training layouts (pretrain:), evaluated at timestep 0 (the log's first
# row), and fine-tuned by PPO; the run folder loads the final policy unless an earlier one
# (timestep 0 included) is better on paired validation draws (select:).
# No BC anchor (anchor:): measured (docs/learning.md, seed 0), the anchor's BC steps collapse the
# policy to 0.00 by 5e4 timesteps (with or without the anchor labels recorded), while without them
# PPO takes the clone from 0.414 to 0.916 on 20 held-out layouts x 50 at 50,240 timesteps (level
# with the student, -0.003 [-0.025, +0.019]) and 0.830 at 102,400 (seed 0); seed 1 without the
# anchor crashed in one update at 5e4 (validation 0.69 -> 0.19; selection kept the step before).
# That seed-0 run was this file's
# previous version with `--set anchor=null --set total_timesteps=1e5 --set eval.freq=5e4 --set
# select.layouts=16 --set select.runs=8`; the 1e5 budget and 2.5e4 candidates here (the peak came
# at 5e4) are not measured as written.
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
env:
  mode: P0
  reward: conditional_survival
  layout_seed: 0
  attacker_layouts: 256
  k_attackers: 8
  k_defenders: 4
n_envs: 64
total_timesteps: 1e5
seed: 0
normalize: {obs: false, reward: false}
eval: {freq: 2.5e4, episodes: 100, mode: P0, layout_seed: 0}
select: {layouts: 32, runs: 16}
checkpoint: {freq: 2.5e4, keep: 6}
torch_threads: 1
