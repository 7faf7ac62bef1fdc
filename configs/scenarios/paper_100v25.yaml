# Paper case study (a): 100 attackers against 25 defenders with 1.5 x range and 2 x fire rate.
# Values: MODEL.md defaults (the research group's parameter blocks); every field is overridable.
name: paper_100v25
mode: P2
n_attackers: 100
n_defenders: 25
alpha_cohesion: 0.5
d0: 1.0
d1: 6.0
alpha_repulsion: 6.0
s0: 3.0
k_leader: 5.0
damping: 5.0
attacker_max_accel: 10.0
r_min: 0.05
lambda_a: 0.05
sigma_a: 2.0
lambda_d: 0.1      # 2 x lambda_a
sigma_d: 3.0       # 1.5 x sigma_a
defender_max_accel: 1.0
defender_max_speed: null
t_final: 60.0
dt: 0.05
hvu_pos: [0.0, 0.0, 0.0]
attacker_distance: 40.0
attacker_spread: 10.0
attacker_direction: [1.0, 0.0, 0.0]
defender_radius: 8.0
defender_cap_angle: 60.0
