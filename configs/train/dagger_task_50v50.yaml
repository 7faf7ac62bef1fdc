# DAgger on the paper_50v50 task of the calibrated suite (configs/suites/paper_calibrated.yaml: 45-55 attackers
# against 50 defenders, the swarm's approach, gains and weapons drawn), as dagger_task_small: trained on the
# task's training draws only; the student is a residual on each draw's own open-loop plan (P2, order 7, 20
# iterations at t = 0) and distils "MPC from the per-draw plan" (re-plans every 5 s, 3 iterations). Fewer
# engagements per round than the small task's (the teacher costs ~1.7 s per engagement at 100 bodies).
# swarm benchmark --suite paper_calibrated trains it (row "DAgger student on the per-draw plan").
name: dagger_task_50v50
scenario: paper_50v50
algo: dagger
dagger:
  task: paper_calibrated:paper_50v50
  teacher: "mpc:draw_plan?replan_every=5&iters=3"
  rounds: 6             # the student still improved at round 4 (validation 0.51 -> 0.76 at round 5): rounds do not
                        # depend on the total, so this trained as 4 rounds resumed with --set dagger.rounds=6
  runs: 64              # P0 engagements per round: 8 on each of 8 training draws
  layouts: 8            # training draws per round, cycled through a pool of 32
  layout_pool: 32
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
eval: {freq: 1, episodes: 64, mode: P0}
select: {layouts: 12, runs: 8}
checkpoint: {freq: 1, keep: 1}
torch_threads: 1
