optimize:
  scenario: paper_50v50
  mode: P0
  order: 7
  layout_seed: 0
  iters: 20
  stationary_iters: 10
  starts:
  - init
  lr: 0.05
  lr_final: 0.01
  objective: log_hazard
  w_attackers: null
  w_defenders: 0.0
  layouts: 1
  dtype: float32
  checkpoint_every: 5
  time_limit: null
  overrides: {}
  p0_select_every: 4
  p0_select_runs: 400
  p0_screen_runs: 100
  p0_finalists: 3
  p0_runs: 32
  p0_resample_every: 5
  init: runs/issue26_task/p2_long/trajectory.npz
  task:
    suite: paper_calibrated
    data:
      name: paper_50v50
      note: 50 v 50, nominal weapons on both sides; lambda_d to calibrate
      scenario: paper_50v50
      attackers:
      - 45
      - 55
      defenders: 50
      azimuth:
      - -30
      - 30
      elevation:
      - -10
      - 15
      distance:
      - 30
      - 40
      spread:
      - 8
      - 12
      params:
        lambda_a:
        - 0.045
        - 0.055
        sigma_a: 3.2
        sigma_d: 2.0
        lambda_d: 0.02
        k_leader:
        - 4.5
        - 5.5
      overrides:
        dt: 0.1
  draw: 0
scenario:
  name: paper_50v50
  mode: P0
  n_attackers: 54
  n_defenders: 50
  alpha_cohesion: 0.5
  d0: 1.0
  d1: 6.0
  alpha_repulsion: 6.0
  s0: 3.0
  k_leader: 5.18606493987106
  damping: 5.0
  attacker_max_accel: 10.0
  r_min: 0.05
  lambda_a: 0.0461967195895407
  sigma_a: 3.2
  lambda_d: 0.02
  sigma_d: 2.0
  defender_max_accel: 1.0
  defender_max_speed: null
  t_final: 60.0
  dt: 0.1
  survival_threshold: 0.5
  hvu_pos:
  - 0.0
  - 0.0
  - 0.0
  attacker_distance: 37.84675544099083
  attacker_spread: 10.316343944869192
  attacker_direction:
  - 0.984150350131377
  - 0.16566084074412163
  - -0.06328170494099267
  defender_radius: 8.0
  defender_cap_angle: 60.0
  interaction: auto
  kernel_tolerance: 1.0e-06
  neighbor_skin: 1.0
  compile_kernel: false
task_draw:
  task: paper_50v50
  label: p1000000-l1000000
  param_seed: 1000000
  layout_seed: 1000000
  heldout: true
  values:
    attackers: 54
    defenders: 50
    azimuth: 9.554956133075748
    elevation: -3.6281989320540298
    distance: 37.84675544099083
    spread: 10.316343944869192
    defender_radius: 8.0
    defender_cap_angle: 60.0
    params.lambda_a: 0.0461967195895407
    params.sigma_a: 3.2
    params.sigma_d: 2.0
    params.lambda_d: 0.02
    params.k_leader: 5.18606493987106
