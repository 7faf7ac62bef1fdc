# PPO, residual on the Bernstein (P2) plan of small_20v5, layout seed 0 (issue 13, item 1).
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small
# Every training engagement starts from the plan's layout (env.layout_seed); the base action is the
# plan tracker's at each 0.5 s decision (held, as the VecEnv holds every action), the policy adds a
# correction. Trained in P2: the plan tracker needs every engagement of the batch at the same time,
# which P0's early terminations (independent auto-resets) break. Measured: 180 s at load ~3; its P0
# evaluations (100 runs) read 0.70 at timestep 0 (the plan tracker held per decision), then 0.70, 0.66, 0.61,
# 0.64, final 0.60: PPO in P2 degrades its base (docs/ppo_p2_drift.md); the kept best model is the base.
name: ppo_plan_small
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
  residual: plan:runs/opt_small
  net_arch: [128, 128]
  activation: tanh
  log_std_init: -2.0
env:
  mode: P2
  layout_seed: 0
  shaping_attackers: 0.05
  k_attackers: 8
  k_defenders: 4
n_envs: 64
total_timesteps: 1e6
seed: 0
normalize: {obs: false, reward: false}
eval: {freq: 2.5e5, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1e5, keep: 3}
torch_threads: 1
