# DAgger (algo: dagger): receding-horizon re-planning (MPC, agents/mpc.py) distilled into a feedback
# policy, residual on the Bernstein (P2) plan of small_20v5, layout seed 0. Round 0 lets the teacher
# act (behaviour cloning); later rounds let the student act while the teacher re-plans beside it from
# the states the student reaches and labels every decision (Ross et al. 2011). Collected in P0, so the
# labels answer P0's random losses, which is where feedback beats the plan. The student then acts in
# well under a millisecond per decision, with no optimisation online.
# Measured: 653 s for 4 rounds at load ~4 (2 cores, one thread); the best student (round 2's) scores
# 0.885 [0.833, 0.922] on layout 0 (P0, 200 runs, seed 0; the open-loop plan 0.710) and 0.871 [0.849, 0.890]
# on 20 held-out layouts x 50 (README, section Training defenders).
# The plan first:  swarm optimize --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small
name: dagger_mpc_small
scenario: small_20v5
algo: dagger
dagger:
  teacher: "mpc:runs/opt_small?replan_every=5&iters=1&window=20"
  rounds: 4
  runs: 200             # P0 engagements per round, one batch
  layouts: 1            # the nominal attackers only (the plan's layout)
  teacher_rounds: 1
  mode: P0
  epochs: 10
  batch_size: 1024
  lr: 1e-3
policy:
  residual: plan:runs/opt_small
  plan_lookahead: 2.0   # plan features: offsets to the plan now and 2 s ahead
  net_arch: [256, 256]
  activation: tanh
env:
  layout_seed: 0
  k_attackers: 8
  k_defenders: 4
eval: {freq: 1, episodes: 100, mode: P0, layout_seed: 0}
checkpoint: {freq: 1, keep: 1}
torch_threads: 1
