# small_20v5 on 20 held-out attacker layouts (seeds never used to fit anything) x 50 P0 draws each, against
# the defenders of layout seed 0; paired across controllers. Per-layout Bernstein: one optimisation per
# held-out layout (all 20 in one batch, 40 iterations); robust plan: one plan for 8 training layouts, optimised once;
# MPC re-plans every engagement from the robust plan. The table gives each controller's compute.
# `swarm compare --config compare_heldout_small --out runs/heldout_small`.
name: compare_heldout_small
scenario: small_20v5
mode: P0
runs: 50
seed: 0
layout_seed: 0
heldout_layouts: 20
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy pursuit, spec: greedy}
  - {label: per-layout Bernstein (P2), optimize: {mode: P2, iters: 40}}
  - {label: robust plan (8 layouts), optimize: {mode: P2, iters: 40, stationary_iters: 0, layouts: 8}}
  - {label: MPC from the robust plan, spec: "mpc:@robust plan (8 layouts)?replan_every=5&iters=1"}
