# DAgger (algo: dagger) as dagger_mpc_small, on an early-stopped Bernstein (P2) plan of small_20v5: 20
# iterations at order 12 (swarm demo's optimisation). Optimised less in P2 (J = -7.19 against -10.41), this
# plan does better under P0 (0.900 against 0.710 open loop): the 60 iterations over-fit the P2 model. Round 0 lets the teacher
# act (behaviour cloning); later rounds let the student act while the teacher re-plans beside it from
# the states the student reaches and labels every decision (Ross et al. 2011). Collected in P0, so the
# labels answer P0's random losses, which is where feedback beats the plan. The student then acts in
# well under a millisecond per decision, with no optimisation online.
# Measured: 442 s for 4 rounds at load ~3; the best student (round 3's) scores 0.910 [0.862, 0.942] on layout 0
# (P0, 200 runs, seed 0; its plan open loop 0.900, MPC from it 0.935) and 0.925 [0.907, 0.940] on 20 held-out
# layouts x 50 (the plan open loop 0.881).
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --order 12 --iters 20 --out runs/opt_small_early
name: dagger_mpc_early_small
scenario: small_20v5
algo: dagger
dagger:
  teacher: "mpc:runs/opt_small_early?replan_every=5&iters=1&window=20"
  rounds: 4
  runs: 200             # P0 engagements per round, one batch
  layouts: 1            # the nominal attackers only (the plan's layout)
  teacher_rounds: 1
  mode: P0
  epochs: 10
  batch_size: 1024
  lr: 1e-3
policy:
  residual: plan:runs/opt_small_early
  plan_lookahead: 2.0   # plan features: offsets to the plan now and 2 s ahead
  net_arch: [256, 256]
  activation: tanh
env:
  layout_seed: 0
  k_attackers: 8
  k_defenders: 4
eval: {freq: 1, episodes: 100, mode: P0, layout_seed: 0}
# the folder loads the final round's student unless an earlier round beats it on 32 training-distribution
# layouts x 16 P0 draws by a paired interval (issue 28: the 100-run layout-0 evaluation tied and kept round 1)
select: {layouts: 32, runs: 16}
checkpoint: {freq: 1, keep: 1}
torch_threads: 1
