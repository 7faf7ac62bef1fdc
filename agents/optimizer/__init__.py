"""Open-loop optimisation of Bernstein defender trajectories (MODEL.md "Objective", "Open-loop ...").

Problem: over the free control points X = C[:, 2:] (C_0 = the defenders' positions and
C_1 = C_0 + v_0 T / n fixed, T the horizon) minimise, under P1, P2 or P3, one of

* ``objective="log_hazard"`` (the default):
  J(X) = log H_0(t_f) - w_att * log D(t_f) + w_def * sum_k (Q^D_k(t_0) - Q^D_k(t_f)),
* ``objective="hazard"``:
  J(X) = H_0(t_f) + w_att * sum_i Q^A_i(t_f) + w_def * sum_k (Q^D_k(t_0) - Q^D_k(t_f)),

where H_0 = -log Q_0 is the HVU's accumulated hazard and D = sum_i Q^A_i(t_0) (1 - exp(-H^A_i))
the expected number of attackers destroyed, subject to |A_j,c| <= u_max for every acceleration
control point A = n (n - 1) / T^2 * second differences of C (and |V_j,c| <= v_max / sqrt 3 for
the velocity control points when ``defender_max_speed`` is set: the box of half-width
v_max / sqrt 3 lies inside the ball |v| <= v_max, so the bound holds for all t).

Why log H_0 (the default): every objective here is a monotone transform of Q_0(t_f) (plus
weights), so all have the paper's minimisers, but only log H_0 keeps its gradient where the model
already calls the HVU safe. With a good plan H_0 is 1e-27 in P2 while P0 still loses the HVU in
a third of the runs; H_0 and 1 - Q_0 are then flat (their gradient is of the size of H_0) and
the forward kernel's cap made them exactly flat, so the optimiser stopped at its first iterate.
log H_0 moves by one unit for every factor e of margin however safe the HVU already is, and it
is computed in log space for every distance (:func:`swarm_env.sim.kernels.log_hazards`), so neither
it nor its gradient has a floor. The attackers' term -log D does what the existing weight on
sum Q^A did near the fight (where D ~ N its gradient is that of sum Q^A, divided by D) and,
computed in log space too, keeps a gradient that points the defenders at the swarm when they are
far from it, where sum Q^A is flat: MODEL.md's "drift away from the fight". ``hazard`` is the
previous objective, kept for comparison (``swarm optimize --objective hazard``).

The same optimiser serves three callers. ``swarm optimize``: one plan for one layout, its iterates validated in P0 (the best under P0 is
returned: :mod:`.p0`; ``mode="P0"`` optimises E_P0[HVU survival] itself). Robust
plans (``layouts = K``): one plan for the mean over K sampled attacker layouts (the defenders'
deployment is ours and fixed), the uncertain-parameter formulation of Walton et al. (Sensors
2022), using the batch dimension of the simulator. Receding-horizon re-planning
(:mod:`agents.mpc`): B independent plans from B measured states, one per engagement, in one
batched optimisation (:meth:`TrajectoryObjective.from_state`).

Method (why this one): **projected Adam in position control points**. Each iteration takes an
Adam step on X (an exact gradient from autograd through the simulator), then projects X onto the
feasible set in the Euclidean metric of the *position* control points. The constraint set splits
into independent polytopes (one per plan, defender and coordinate); with C_0, C_1 fixed the map
x -> A is lower triangular and invertible, so the projection is the bounded least-squares problem
min_z ||L^{-1} z - (y + L^{-1} b)|| over the box |z| <= u_max. It is solved for all polytopes at
once by a primal-dual active-set method (batched 14 x 14 solves, warm-started from the clipped
point; exact at convergence, the KKT conditions are checked) with scipy's BVLS as the fallback for
any polytope that has not converged; with a speed cap it is a small QP (SLSQP). The iterates are
feasible at every iteration (the bound holds for all t, by the convex hull property, not only on
the grid), and steps are measured in position units as MODEL.md advises. Full SLSQP over ~1000
variables would need many more objective evaluations per iteration; a reparametrisation in
acceleration control points satisfies the box trivially but is ill-conditioned (double
integration over t_f = 60 turns small steps into large displacements).

Starts: the stationary layout and a heuristic guess: the best, by one forward rollout, of
rest-to-rest moves to points on the swarm's predictable approach path (walls across the axis)
and to shells around the HVU, each scaled so that its acceleration control points satisfy the
bound. The best iterate over all starts is returned.

Precision: float32 by default (the hazards are accumulated as logs, which float32 holds to ~1e-6
relative); float64 is available (the finite-difference tests use it).

Modules: :mod:`.p0` (P0 validation of iterates and the P0 objective), :mod:`.projection` (the feasible set and the projection onto it), :mod:`.objective`
(J and its gradient through the simulator), :mod:`.loop` (projected Adam, the one loop),
:mod:`.guesses` (the heuristic starts) and :mod:`.run` (the settings, checkpoints, and the runs of
``swarm optimize`` and of the per-layout baselines). Every name below is importable from here.
"""

from .guesses import best_guess, fit_move, heuristic_guesses
from .loop import AdamState, adam_iterations, rejection_margin
from .objective import (
    DEFAULT_W_ATTACKERS,
    OBJECTIVES,
    TrajectoryObjective,
    all_flags_alive,
    log_hazard_objective,
    log_hazard_terms,
)
from .p0 import P0_OBJECTIVE_SEED, P0_VALIDATION_SEED, P0Objective, P0Validator, p0_paths
from .projection import TrajectoryProjection
from .run import (
    OptimizeConfig,
    OptimizeResult,
    TimeLimitReached,
    build_objective,
    load_checkpoint,
    optimize_layouts,
    optimize_trajectories,
    save_checkpoint,
)

__all__ = [
    "DEFAULT_W_ATTACKERS",
    "OBJECTIVES",
    "P0_OBJECTIVE_SEED",
    "P0_VALIDATION_SEED",
    "AdamState",
    "OptimizeConfig",
    "OptimizeResult",
    "P0Objective",
    "P0Validator",
    "TimeLimitReached",
    "TrajectoryObjective",
    "TrajectoryProjection",
    "adam_iterations",
    "all_flags_alive",
    "best_guess",
    "build_objective",
    "fit_move",
    "heuristic_guesses",
    "load_checkpoint",
    "log_hazard_objective",
    "log_hazard_terms",
    "optimize_layouts",
    "optimize_trajectories",
    "p0_paths",
    "rejection_margin",
    "save_checkpoint",
]
