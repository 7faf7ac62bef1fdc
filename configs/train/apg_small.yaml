# Analytic policy gradients (algo: apg) on small_20v5: a feedback policy shared by the defenders,
# from scratch (no base controller), trained by backpropagation through the P2 simulator on the
# defenders of layout seed 0 facing sampled training attacker layouts (never the held-out ones).
# Budget: about 15 minutes on 2 CPU cores. For the residual on the Bernstein plan see apg_plan_small.
name: apg_small
scenario: small_20v5
algo: apg
apg:
  iterations: 60
  layouts: 8            # per iteration: the nominal attackers + 7 from the pool
  layout_pool: 64
  include_nominal: true
  mode: P2
  lr: 3e-3
  lr_final: 3e-4
  grad_clip: 1.0
  window: null
  w_attackers: 1.0
  w_defenders: 0.0
policy:
  net_arch: [64, 64]
  activation: tanh
env:
  layout_seed: 0
  k_attackers: 8
  k_defenders: 4
eval: {freq: 10, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 5, keep: 3}
torch_threads: 1
