# DAgger on a TASK (issue 27): the small_20v5 task of the calibrated suite (configs/suites/paper_calibrated.yaml:
# 16-24 attackers, approach azimuth +-30 deg, distance 30-40, the swarm's gains and weapons drawn), trained on
# its training draws only. The student is a residual on each draw's own open-loop plan (policy.draw_plan: the
# leaderboard's per-draw plan, P2, order 7, 20 iterations, made at t = 0 from the draw's initial state) and
# distils the leaderboard's "MPC from the per-draw plan" (re-plans every 5 s, 3 iterations) on the states the
# student reaches. The periodic evaluation and select: use the task's validation draws (their own seed stream).
# swarm benchmark --suite paper_calibrated trains it (row "DAgger student on the per-draw plan") and
# evaluates it on the held-out draws beside the others.
name: dagger_task_small
scenario: small_20v5
algo: dagger
dagger:
  task: paper_calibrated:small_20v5
  teacher: "mpc:draw_plan?replan_every=5&iters=3"
  rounds: 4
  runs: 192             # P0 engagements per round: 12 on each of 16 training draws
  layouts: 16           # training draws per round, cycled through a pool of 64
  layout_pool: 64
  teacher_rounds: 1
  mode: P0
  epochs: 10
  batch_size: 1024
  lr: 1e-3
  eval_draws: 8
policy:
  residual: draw_plan
  draw_plan: {mode: P2, iters: 20, order: 7}
  plan_lookahead: 2.0
  net_arch: [256, 256]
  activation: tanh
env:
  k_attackers: 8
  k_defenders: 4
eval: {freq: 1, episodes: 96, mode: P0}
select: {layouts: 16, runs: 8}
checkpoint: {freq: 1, keep: 1}
torch_threads: 1
