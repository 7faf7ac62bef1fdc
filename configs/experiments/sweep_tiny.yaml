# A tiny sweep for tests and smoke runs (seconds): 2 x 2 ratios x 2 replicates, stationary and
# optimised defenders on a shortened small_20v5 (t_final = 6, the swarm starts 5 from the HVU).
name: sweep_tiny
seed: 0
replicates: 2
seeding: per_job
base:
  kind: simulate
  scenario: small_20v5
  scenario_overrides: {t_final: 6.0, attacker_distance: 5.0}
  eval: {mode: P0, runs: 8}
variants:
  - {label: stationary, controller: stationary}
  - label: optimised (P2)
    kind: optimize_evaluate
    optimize: {mode: P2, order: 4, iters: 1, stationary_iters: 0, starts: [heuristic]}
grid:
  sigma_ratio: [1.5, 6]
  lambda_ratio: [2, 8]
summary: {x: sigma_ratio, y: lambda_ratio}
execution: {workers: 2, max_retries: 2, threads_per_job: 1}
