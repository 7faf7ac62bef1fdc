# The same comparison on the paper's 100 v 25 scenario (budgets: optimisation ~10 min each,
# PPO as far as the machine allows: see the README for the budget used).
name: compare_100v25
scenario: paper_100v25
mode: P0
runs: 200
seed: 0
layout_seed: 0
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy pursuit, spec: greedy}
  - {label: screen, spec: screen}
  - {label: Bernstein (P1), optimize: {mode: P1}}
  - {label: Bernstein (P2), optimize: {mode: P2}}
  - {label: Bernstein (P3), optimize: {mode: P3}}
  - {label: PPO shared, train: {config: ppo_shared_100v25}}
