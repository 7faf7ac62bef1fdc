# Analytic policy gradients (algo: apg) from P0 branch points, residual on the Bernstein (P2) plan of
# small_20v5, layout seed 0: each iteration runs the current policy in P0 realisations (no gradient) to a
# random decision time, then differentiates 20 s of P2 from the realised state (Q = the alive flags), so the
# correction learns to react to P0's random losses (trained from t = 0 in P2 it only re-finds the plan).
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small
# The base action is the plan tracker's (every physics step), the policy adds a correction held for
# each 0.5 s decision; its last layer starts at zero, so training starts from the plan's result.
# Trained by backpropagation through the P2 simulator on the plan's defenders facing the nominal
# attackers and sampled training layouts (never the held-out ones). Budget: about 15 minutes on 2 cores.
name: apg_plan_p0_small
scenario: small_20v5
algo: apg
apg:
  iterations: 80
  layouts: 8            # per iteration: the nominal attackers + 7 from the pool
  layout_pool: 64
  include_nominal: true
  mode: P2
  lr: 1e-3
  lr_final: 1e-4
  grad_clip: 1.0
  window: null
  branch_p0: true       # start the differentiable rollouts at P0 branch points
  branch_window: 400    # 20 s of P2 from each branch point
  w_attackers: 1.0
  w_defenders: 0.0
policy:
  residual: plan:runs/opt_small
  plan_lookahead: 2.0   # plan features: offsets to the plan now and 2 s ahead
  net_arch: [64, 64]
  activation: tanh
env:
  layout_seed: 0        # the plan's defenders (and its attackers for the nominal layout)
  k_attackers: 8
  k_defenders: 4
eval: {freq: 10, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 5, keep: 3}
torch_threads: 1
