# The paper suite with the attackers' range sigma_a calibrated so that the per-draw open-loop plan
# (P2, 20 projected-Adam iterations at order 7) lies near 0.5 HVU survival on TRAINING draws
# (docs/leaderboard.md, "The calibrated suite": 4 training draws x 8 P0 runs per value):
#   paper_100v25 sigma_a 2.3 / 2.45 / 2.6 -> 0.844 / 0.442 / 0.019: 2.45
#   paper_50v50  sigma_a 3.1 / 3.2 / 3.3  -> 0.675 / 0.521 / 0.204: 3.2
#   swarm_240v40 sigma_a 2.2 / 2.4 / 2.5 / 2.6 -> 0.992 / 0.919 / 0.553 / 0.274: 2.5
# The leaderboard of this suite on 10 held-out draws is the README's headline.
name: paper_calibrated
runs: 10
draws: 10
# the small task is cheap: 30 held-out draws there, so that its paired intervals can separate rows a few
# hundredths apart (10 draws left +0.07 differences undecided)
task_draws: {small_20v5: 30}
seed: 0
tasks:
  - name: small_20v5
    note: the small scenario's weapons, the swarm's approach and size drawn
    scenario: small_20v5
    attackers: [16, 24]
    defenders: 5
    azimuth: [-30, 30]
    elevation: [-10, 15]
    distance: [30, 40]
    spread: [8, 12]
    params: {lambda_a: [0.045, 0.055], sigma_a: [1.8, 2.2], k_leader: [4.5, 5.5]}
    overrides: {dt: 0.1}
  - name: paper_100v25
    note: the paper's 100 v 25 with nominal defenders (range sigma_d = sigma_a); lambda_d to calibrate
    scenario: paper_100v25
    attackers: [90, 110]
    defenders: 25
    azimuth: [-30, 30]
    elevation: [-10, 15]
    distance: [30, 40]
    spread: [8, 12]
    params: {lambda_a: [0.045, 0.055], sigma_a: 2.45, sigma_d: 2.0, lambda_d: 0.05, k_leader: [4.5, 5.5]}
    overrides: {dt: 0.1}
  - name: paper_50v50
    note: 50 v 50, nominal weapons on both sides; lambda_d to calibrate
    scenario: paper_50v50
    attackers: [45, 55]
    defenders: 50
    azimuth: [-30, 30]
    elevation: [-10, 15]
    distance: [30, 40]
    spread: [8, 12]
    params: {lambda_a: [0.045, 0.055], sigma_a: 3.2, sigma_d: 2.0, lambda_d: 0.02, k_leader: [4.5, 5.5]}
    overrides: {dt: 0.1}
  - name: swarm_240v40
    note: a 240-attacker swarm against 40 defenders of the paper's 1.5 x range; lambda_d to calibrate
    scenario: paper_100v25
    attackers: [220, 260]
    defenders: 40
    azimuth: [-30, 30]
    elevation: [-10, 15]
    distance: [30, 40]
    spread: [10, 14]
    params: {lambda_a: [0.045, 0.055], sigma_a: 2.5, sigma_d: 3.0, lambda_d: 0.05, k_leader: [4.5, 5.5]}
    overrides: {dt: 0.1}
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy, spec: greedy}
  - {label: screen, spec: screen}
  - {label: "open-loop Bernstein (P2)", open_loop: {mode: P2, iters: 20, order: 7}}
  - {label: MPC, spec: "mpc"}
  - {label: "MPC from the per-draw plan", open_loop: {mode: P2, iters: 20, order: 7}, replan: {replan_every: 5.0, iters: 3}}
  # the same without the 20 s window (each re-plan optimises the rest of the engagement): the test of
  # the window as the cause of swarm_240v40's MPC-from-plan row falling below its plan
  - {label: "MPC from the plan, full horizon", open_loop: {mode: P2, iters: 20, order: 7}, replan: {replan_every: 5.0, iters: 3, window: null}, tasks: [swarm_240v40]}
  # learned on each task's TRAINING draws (trained once by this command into OUT/train/TASK/LABEL): the DAgger
  # student of "MPC from the per-draw plan", a residual on the same per-draw plan as the open-loop row, with no
  # optimisation online (its plan is made at t = 0, as the open-loop row's)
  - {label: "DAgger student on the per-draw plan", train: {small_20v5: dagger_task_small, paper_50v50: dagger_task_50v50}}
