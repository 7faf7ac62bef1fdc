# A tiny suite for tests and a first look (seconds): one short, close task.
name: quick
runs: 16
draws: 2
seed: 0
tasks:
  - name: tiny
    scenario: small_20v5
    attackers: [5, 7]
    defenders: 2
    azimuth: [-45, 45]
    elevation: [-10, 10]
    distance: [1.5, 2.0]
    spread: 2.0
    defender_radius: 3.0
    params: {lambda_a: [0.08, 0.12]}
    overrides: {t_final: 2.0, dt: 0.1}
controllers:
  - {label: stationary, spec: stationary}
  - {label: greedy, spec: greedy}
  - {label: "open-loop Bernstein (P2)", open_loop: {mode: P2, iters: 2, order: 3}}
