# Closed loop against open loop on small_20v5 under the same P0 Monte Carlo (200 runs, layout seed 0):
# the P2-optimised Bernstein plan open loop, the same plan tracked with feedback, and receding-horizon
# re-planning (MPC) from it, and MPC distilled into a feedback policy by DAgger (residual on the same plan:
# configs/train/dagger_mpc_small.yaml, which reads the plan from runs/opt_small: run `swarm optimize
# --scenario small_20v5 --mode P2 --iters 60 --out runs/opt_small` first).
# `swarm compare --config compare_closed_loop_small --out runs/cl_small`.
name: compare_closed_loop_small
scenario: small_20v5
mode: P0
runs: 200
seed: 0
layout_seed: 0
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy pursuit, spec: greedy}
  - {label: Bernstein (P2), optimize: {mode: P2, iters: 60}}
  - {label: plan tracking, spec: "plan:@Bernstein (P2)"}
  - {label: MPC (P2 model), spec: "mpc:@Bernstein (P2)?replan_every=5&iters=1"}
  - {label: DAgger student of MPC, train: {config: dagger_mpc_small}}
