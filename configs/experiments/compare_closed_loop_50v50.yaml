# Closed loop against open loop on paper_50v50 under the same P0 Monte Carlo (200 runs, layout seed 0);
# the Bernstein entry is finding (b)'s optimisation (`swarm reproduce` runs the same one).
# `swarm compare --config compare_closed_loop_50v50 --out runs/cl_50v50`.
name: compare_closed_loop_50v50
scenario: paper_50v50
mode: P0
runs: 200
seed: 0
layout_seed: 0
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy pursuit, spec: greedy}
  - {label: Bernstein (P2), optimize: {mode: P2, iters: 50, stationary_iters: 10}}
  - {label: plan tracking, spec: "plan:@Bernstein (P2)"}
  - {label: MPC (P2 model), spec: "mpc:@Bernstein (P2)?replan_every=5&iters=1"}
