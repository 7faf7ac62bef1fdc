# The weapons trade-off study: P0 HVU survival on small_20v5 over a grid of
# sigma_d / sigma_a (defender kernel width relative to the attackers') by
# lambda_d / lambda_a (defender kill rate relative to the attackers'), for stationary
# defenders and for open-loop Bernstein defenders optimised under P2 for each point.
# 18 jobs (9 points x 2 variants); about 5-7 minutes on 2 loaded cores (see the README).
#   swarm sweep --config sweep_ratios --out runs/sweep/sweep_ratios [--backend ray]
name: sweep_ratios
seed: 0
replicates: 1
seeding: paired          # every cell starts from the same layout and sees the same P0 draws
base:
  kind: simulate
  scenario: small_20v5   # sigma_a = 2, lambda_a = 0.05 (the ratios scale sigma_d, lambda_d)
  eval: {mode: P0, runs: 100}
variants:
  - {label: stationary defenders, controller: stationary}
  - label: optimised defenders (P2, order 8)
    kind: optimize_evaluate
    optimize: {mode: P2, order: 8, iters: 20, stationary_iters: 0, starts: [heuristic]}
grid:
  sigma_ratio: [1.5, 4, 12]
  lambda_ratio: [2, 4, 8]
summary: {x: sigma_ratio, y: lambda_ratio}
execution: {max_retries: 2, threads_per_job: 1}
