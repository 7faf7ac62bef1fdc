# DAgger (algo: dagger) over training layouts: receding-horizon re-planning (MPC) from the layout-0
# Bernstein (P2) plan, distilled into a feedback policy (residual on that plan) on 8 attacker layouts per
# round (the nominal one and 7 of a pool of 64 training layouts, never the held-out ones), all against
# the defenders of layout seed 0. The student is then flown on held-out layouts with no optimisation at
# all: milliseconds per layout against the minutes of a per-layout plan.
# Measured: 811 s for 3 rounds at load 3-5 (2 cores, one thread); the student scores 0.915 [0.868, 0.946] on
# layout 0 (P0, 200 runs, seed 0) and 0.899 [0.879, 0.916] on 20 held-out layouts x 50 (README).
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small
name: dagger_mpc_layouts_small
scenario: small_20v5
algo: dagger
dagger:
  teacher: "mpc:runs/opt_small?replan_every=5&iters=1&window=20"
  rounds: 3             # round 3's student was the best of 4 (measured); rounds do not depend on the total
  runs: 200             # P0 engagements per round, 25 on each of the 8 layouts
  layouts: 8
  layout_pool: 64
  include_nominal: true
  teacher_rounds: 1
  mode: P0
  epochs: 10
  batch_size: 1024
  lr: 1e-3
policy:
  residual: plan:runs/opt_small
  plan_lookahead: 2.0
  net_arch: [256, 256]
  activation: tanh
env:
  layout_seed: 0
  k_attackers: 8
  k_defenders: 4
eval: {freq: 1, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1, keep: 1}
torch_threads: 1
