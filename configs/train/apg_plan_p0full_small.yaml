# Analytic policy gradients (algo: apg) from P0 branch points to t_f, residual on the Bernstein (P2)
# plan of small_20v5, layout seed 0. Each iteration runs the current policy in P0 realisations (no
# gradient) to a random decision time, then differentiates P2 from the realised state (Q = the alive
# flags) to t_f, the whole rest of the engagement (a 20 s window rewarded myopic corrections that P0
# punished: apg_plan_p0_small). The batch's loss is the log of its mean HVU loss probability
# (aggregate: log_mean), so branch points in the balance drive the gradient, not those already safe.
# Measured (P0, 100 runs, eval seed 12345, every 10 iterations): 0.67, 0.71, 0.71, 0.70, 0.70, final 0.710
# [0.615, 0.790] in 354 s: it keeps the plan's result and does not improve it (the DAgger config does).
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small
name: apg_plan_p0full_small
scenario: small_20v5
algo: apg
apg:
  iterations: 60
  layouts: 16
  layout_pool: 64
  include_nominal: true
  mode: P2
  lr: 3e-4
  lr_final: 3e-5
  grad_clip: 1.0
  window: null
  branch_p0: true
  branch_window: null   # to t_f
  aggregate: log_mean
  w_attackers: 1.0
  w_defenders: 0.0
policy:
  residual: plan:runs/opt_small
  plan_lookahead: 2.0
  net_arch: [64, 64]
  activation: tanh
env:
  layout_seed: 0
  k_attackers: 8
  k_defenders: 4
eval: {freq: 10, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 5, keep: 3}
torch_threads: 1
