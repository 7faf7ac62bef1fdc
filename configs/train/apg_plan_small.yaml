# Analytic policy gradients (algo: apg), residual on the Bernstein (P2) plan of small_20v5, layout seed 0.
# Measured: 40 iterations in 396 s at load ~3 (the 60 of an earlier run took 1,149 s at load 4-7 and
# evaluated flat after iteration 20); P0 0.715 [0.649, 0.773] on layout 0 (200 runs), 0.706 on 20 held-out x 50.
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small
# The base action is the plan tracker's (every physics step), the policy adds a correction held for
# each 0.5 s decision; its last layer starts at zero, so training starts from the plan's result.
# Trained by backpropagation through the P2 simulator on the plan's defenders facing the nominal
# attackers and sampled training layouts (never the held-out ones). Budget: about 15 minutes on 2 cores.
name: apg_plan_small
scenario: small_20v5
algo: apg
apg:
  iterations: 40
  layouts: 8            # per iteration: the nominal attackers + 7 from the pool
  layout_pool: 64
  include_nominal: true
  mode: P2
  lr: 1e-3
  lr_final: 1e-4
  grad_clip: 1.0
  window: null          # full backpropagation over the 1,200 steps (stable here; see README)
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
