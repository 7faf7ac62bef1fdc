# Every controller kind on small_20v5 under the same P0 Monte Carlo (200 runs, one layout).
# Trained policies and optimised trajectories are built into OUT/artifacts/ and reused on reruns.
name: compare_small
scenario: small_20v5
mode: P0
runs: 200
seed: 0
layout_seed: 0
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy pursuit, spec: greedy}
  - {label: screen, spec: screen}
  - {label: Bernstein (P1), optimize: {mode: P1, iters: 60}}
  - {label: Bernstein (P2), optimize: {mode: P2, iters: 60}}
  - {label: Bernstein (P3), optimize: {mode: P3, iters: 60}}
  - {label: plan tracking (P2 plan), spec: "plan:@Bernstein (P2)"}
  - {label: MPC (P2 plan), spec: "mpc:@Bernstein (P2)?replan_every=5&iters=1"}
  - {label: PPO shared, train: {config: ppo_shared_small}}
  - {label: PPO centralised, train: {config: ppo_central_small}}
