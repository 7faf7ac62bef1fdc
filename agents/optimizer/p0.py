"""P0 (Monte Carlo) for the open-loop optimiser: validation of its iterates, and a P0 objective.

Why: P1-P3 are expected-value surrogates, and the optimiser exploits them. On small_20v5 layout 0
the long P2 plan (order 15, 60 iterations) has a P2 loss 1 - Q_0 of 5e-5 but loses the HVU in
P0 in 44 % of the runs, where the plan of iteration 20 loses it in 12 %. Two remedies live here:

* :class:`P0Validator`: the P0 HVU survival of an iterate on fixed **validation draws** (the seed
  :data:`P0_VALIDATION_SEED`, the same draws for every iterate: common random numbers, so the
  differences between iterates are not drowned in Monte Carlo noise); the optimiser returns the
  best iterate under it (``OptimizeConfig.p0_select_every``).
* :class:`P0Objective`: the plan optimised for E_P0[HVU survives] directly (``mode="P0"``).

Seeds (why they are disjoint from every evaluation): every command that evaluates in P0 takes its
seed from the command line, and the CLI's seeds are whole numbers in [0, 2**63 - 1]
(:func:`train.commands._args.seed`). The streams here use negative seeds, which no evaluation
can name, and which differ from each other: the validation draws use :data:`P0_VALIDATION_SEED`,
the objective's draws :data:`P0_OBJECTIVE_SEED` - epoch. Engagement b of a seed s is keyed by the
32-bit hash ``engagement_key(s, b)``; the tests also check that these keys meet none of the keys
of the evaluation seeds 0..29 at 1,000 runs each.

The estimator of the P0 objective (and why it is unbiased). Write E for the realised removal
events of the attackers and defenders (who is removed at which step) and x for the plan. Given
E the engagement is deterministic and differentiable in x. The HVU shoots nobody and nothing
reads its alive flag but its own removal (the attackers are pulled to its position, not to its
flag), so given the path its survival probability is R(x, E) = prod_t r_0(t), the product of its
per-step survival factors along the realised path (MODEL.md, P0). Hence, Rao-Blackwellising the
HVU's own draws,

    S(x) = E_P0[HVU survives] = sum_E P(E; x) R(x, E),
    dS/dx = E[ dR/dx (E fixed) + R dlog P(E; x)/dx ],

where log P(E; x) = sum over (alive agent j, step t) of log r_j(t) if j survives the step, else
log(1 - r_j(t)), r_j the factor the simulator draws j's removal against. The first term is the
pathwise part (autograd through the positions with the realised events held fixed); the second,
the score-function part, accounts for the events moving with x (a removal is a jump no pathwise
derivative sees). With B realisations the estimate is

    g = (1/B) sum_b [ dR_b/dx + (R_b - beta_b) dlog P_b/dx ],   beta_b = mean of R over the others,

the leave-one-out baseline: beta_b does not depend on realisation b, so E[beta_b dlog P_b] = 0 and
g stays unbiased, while the score term's variance falls by the spread of R about its mean. R
itself (not the indicator of survival) is what is averaged: Var R <= Var 1[survives], and R has
a pathwise gradient where the indicator has none. The loss minimised is J = 1 - mean_b R_b (an
unbiased estimate of P0's loss probability). Common random numbers: the draws are those of one
seed for ``resample_every`` iterations (default: all of them, sample-average approximation), so
the change of J between iterates is the plan's, not the sample's; the P0 validation draws are
another stream, so the selected iterate is not the one that fits this sample best.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from swarm_env import Simulator, layout_set
from swarm_env.sim.rng import engagement_key
from swarm_env.sim.stats import wilson_interval

from ..bernstein import BernsteinTrajectory
from .objective import TrajectoryObjective

__all__ = ["P0_OBJECTIVE_SEED", "P0_VALIDATION_SEED", "P0Objective", "P0Validator", "p0_paths", "stream_keys"]

#: seed of the P0 validation draws of the optimiser's iterates (negative: no CLI evaluation seed)
P0_VALIDATION_SEED = -(2**40)
#: seed of the P0 objective's first draws (epoch e uses P0_OBJECTIVE_SEED - e)
P0_OBJECTIVE_SEED = -(2**41)


def stream_keys(seed: int, runs: int) -> set[int]:
    """The 32-bit engagement keys of ``runs`` engagements of ``seed`` (for disjointness checks)."""
    return {engagement_key(int(seed), b) for b in range(runs)}


def _log1m_exp(a: torch.Tensor) -> torch.Tensor:
    """log(1 - exp(a)) for a <= 0 (the log-probability of a removal whose survival factor is e^a)."""
    a = a.clamp(max=-1e-30)
    near = a > -0.693  # each branch computed on an input where it is finite (no nan in the gradient)
    return torch.where(near, torch.log(-torch.expm1(torch.where(near, a, -1.0))),
                       torch.log1p(-torch.exp(torch.where(near, -1.0, a))))


def p0_paths(sim: Simulator, start: Any, grid: torch.Tensor, score: bool = False) -> dict[str, torch.Tensor]:
    """B P0 realisations of a prescribed defender grid from ``start`` (the simulator's physics).

    Args:
        sim: a P0 simulator of batch B (its seed gives the draws).
        start: the state to start from (the batch's initial state).
        grid: (T+1, M, 3) or (T+1, B, M, 3) defender positions on the step grid (may need grad).
        score: also accumulate ``log_p``, the log-probability of the realised attacker and
            defender removal events (the score-function part of the gradient).

    Returns a dict of (B,) tensors: ``alive`` (the HVU alive at t_f by its own draws),
    ``log_r`` (log of the HVU's conditional survival along the realised path, sum_t log r_0(t)),
    ``log_p`` (when ``score``), ``attackers_destroyed`` and ``defenders_lost``.
    """
    if sim.mode != "P0":
        raise ValueError(f"p0_paths needs a P0 simulator, got mode {sim.mode!r}")
    sim.set_state(start)
    st, ev = sim.state, sim._eval
    if grid.dim() == 3:
        grid = grid[:, None].expand(-1, sim.batch_size, -1, -1)
    log_r = torch.zeros(sim.batch_size, dtype=sim.dtype, device=sim.device)
    log_p = torch.zeros_like(log_r)
    for j in range(1, grid.shape[0]):
        nxt, ev_next = sim._advance(st, ev, None, grid[j], None)
        log_r = log_r + ev.log_hvu  # the factor of step t_k -> t_k+1 is the evaluation at t_k
        if score:
            for alive, now, lf in ((st.attacker_alive, nxt.attacker_alive, ev.log_att),
                                   (st.defender_alive, nxt.defender_alive, ev.log_def)):
                # the removal branch on a dummy factor where the agent survived (no 0 * inf in the gradient)
                lp = torch.where(now, lf, _log1m_exp(torch.where(now, torch.full_like(lf, -1.0), lf)))
                log_p = log_p + torch.where(alive, lp, torch.zeros_like(lp)).sum(-1)
        st, ev = nxt, ev_next
    out = dict(alive=st.hvu_alive, log_r=log_r, attackers_destroyed=(~st.attacker_alive).sum(-1).to(sim.dtype),
               defenders_lost=(~st.defender_alive).sum(-1).to(sim.dtype))
    if score:
        out["log_p"] = log_p
    return out


class _P0Batch:
    """P0 realisations of a (shared) plan of ``base``: its layouts, ``runs`` draws each."""

    def __init__(self, base: TrajectoryObjective, runs: int, seed: int, dtype: torch.dtype | None = None) -> None:
        if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 2:
            raise ValueError(f"runs must be an integer >= 2 (P0 realisations), got {runs!r}")
        if not base.shared or base.start_step != 0:
            raise ValueError("P0 validation and the P0 objective take a shared plan from t = 0")
        self.base, self.runs, self.seed = base, int(runs), int(seed)
        self.dtype = base.dtype if dtype is None else dtype
        sc = base.scenario.replace(mode="P0")
        if base.attacker_layouts is None:  # an objective of given positions (a task draw's): those
            if base.attacker_pos.shape[0] != 1:
                raise ValueError("P0 validation and the P0 objective of given positions take one engagement's state")
            att = base.attacker_pos.to(self.dtype).repeat(self.runs, 1, 1)
            dfd = base.defender_pos[0].to(self.dtype)
            self.n_layouts = 1
        else:
            layouts = list(base.attacker_layouts)
            att, dfd = layout_set(sc, base.layout_seed, layouts, self.runs, dtype=self.dtype)
            self.n_layouts = len(layouts)
        self.sim = Simulator(sc, batch_size=self.n_layouts * self.runs, seed=self.seed, dtype=self.dtype)
        self.start = self.sim.reset(attacker_pos=att, defender_pos=dfd)

    def reseed(self, seed: int) -> None:
        if int(seed) != self.seed:
            self.seed = int(seed)
            att, dfd = self.start.attacker_pos, self.start.defender_pos[0]
            self.start = self.sim.reset(seed=self.seed, attacker_pos=att, defender_pos=dfd)

    def grid(self, x_t: torch.Tensor) -> torch.Tensor:
        return self.base.grid(x_t.to(self.base.dtype)).to(self.dtype)


class P0Validator:
    """The P0 HVU survival of plans on fixed validation draws (common random numbers).

    ``runs`` realisations per attacker layout of ``base`` (its layouts: layout 0's for a single
    plan, the K layouts of a robust one), keyed by ``seed`` (default :data:`P0_VALIDATION_SEED`).
    """

    def __init__(self, base: TrajectoryObjective, runs: int = 200, seed: int = P0_VALIDATION_SEED) -> None:
        self._batch = _P0Batch(base, runs, seed)
        self.runs, self.seed, self.n_evals = self._batch.runs, self._batch.seed, 0

    def __call__(self, x: np.ndarray) -> dict[str, float]:
        """``survival`` (fraction alive, Wilson 95 % ``lo``/``hi``), ``survival_rb`` (mean of the HVU's
        conditional survival along each path: the same expectation, lower variance) with its
        standard error ``se_rb``, and the mean attackers destroyed and defenders lost."""
        b = self._batch
        with torch.no_grad():  # the simulator's rollout (its fused native step where available): in P0
            # its hvu_log_q is the HVU's conditional log-survival along the path, p0_paths' log_r
            b.sim.set_state(b.start)
            h = b.sim.rollout(defender_pos=b.grid(torch.as_tensor(np.asarray(x), dtype=b.base.dtype)))
        fin = h.final
        out = dict(alive=fin.hvu_alive, log_r=h.hvu_log_q[-1],
                   attackers_destroyed=(~fin.attacker_alive).sum(-1), defenders_lost=(~fin.defender_alive).sum(-1))
        self.n_evals += 1
        n = b.sim.batch_size
        alive = float(out["alive"].double().sum())
        r = out["log_r"].double().exp().cpu().numpy()
        lo, hi = wilson_interval(alive, n)
        return dict(survival=alive / n, lo=lo, hi=hi, survival_rb=float(r.mean()),
                    se_rb=float(r.std(ddof=1) / math.sqrt(n)), runs=n,
                    attackers_destroyed=float(out["attackers_destroyed"].double().mean()),
                    defenders_lost=float(out["defenders_lost"].double().mean()))


class P0Objective:
    """J(x) = 1 - E_P0[HVU survives] by sample-average approximation, with an unbiased gradient.

    The estimator and why it is unbiased: the module docstring. ``base`` supplies the plan's
    geometry (the fixed control points, the grid, the projection, the layouts); its mode is not
    used. ``runs`` realisations per layout, drawn from ``seed - epoch`` where the epoch advances
    every ``resample_every`` evaluations with a gradient (0: never, the default: one fixed sample).
    The interface is :class:`TrajectoryObjective`'s that :func:`adam_iterations` uses.
    """

    mode = "P0"

    def __init__(self, base: TrajectoryObjective, runs: int = 64, seed: int = P0_OBJECTIVE_SEED,
                 resample_every: int = 0, baseline: bool = True) -> None:
        if isinstance(resample_every, bool) or not isinstance(resample_every, (int, np.integer)) or resample_every < 0:
            raise ValueError(f"resample_every must be an integer >= 0 (0: one fixed sample), got {resample_every!r}")
        self.base, self.resample_every, self.baseline = base, int(resample_every), bool(baseline)
        self.seed0 = int(seed)
        self._batch = _P0Batch(base, runs, seed)
        self.runs = self._batch.runs
        self.n_evals, self._grad_evals = 0, 0
        for name in ("projection", "fixed", "shared", "scenario", "order", "layout_seed", "attacker_layouts",
                     "attacker_pos", "defender_pos", "start_step", "dtype", "w_attackers", "w_defenders"):
            setattr(self, name, getattr(base, name))
        self.objective = "p0_survival"

    # -- the geometry, as the base objective's ----------------------------------------------------
    @property
    def n_problems(self) -> int:
        return 1

    @property
    def batch_size(self) -> int:
        return self._batch.sim.batch_size

    @property
    def free_shape(self) -> tuple[int, ...]:
        return self.base.free_shape

    def stationary_free(self) -> np.ndarray:
        return self.base.stationary_free()

    def control_points(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        return self.base.control_points(x)

    def trajectory(self, x: np.ndarray, **meta: Any) -> BernsteinTrajectory:
        return self.base.trajectory(x, **{"mode": "P0", "objective": self.objective, "p0_runs": self.runs, **meta})

    def rollout(self, x: np.ndarray, mode: str | None = None):
        """A recorded deterministic rollout of x for figures (P2 unless ``mode`` says otherwise)."""
        return self.base.rollout(x, mode=mode or "P2")

    # -- the objective ---------------------------------------------------------------------------
    def estimate(self, x: np.ndarray, grad: bool = False, baseline: bool | None = None, pathwise: bool = True,
                 score: bool = True) -> tuple[float, np.ndarray | None, dict[str, Any]]:
        """J = 1 - mean R, its gradient estimate when ``grad``, and per-realisation pieces.

        ``baseline`` (default: the objective's), ``pathwise=False`` (the score part only) and
        ``score=False`` (the pathwise part only: biased, it misses the removal events) are for
        the tests that dissect the estimator. The info holds ``r`` (B,) and ``alive`` (B,).
        """
        b = self._batch
        use_baseline = self.baseline if baseline is None else baseline
        if grad and self.resample_every:
            b.reseed(self.seed0 - self._grad_evals // self.resample_every)
        self.n_evals += 1
        x_t = torch.as_tensor(np.asarray(x), dtype=b.base.dtype).clone().requires_grad_(grad)
        with torch.set_grad_enabled(grad):
            out = p0_paths(b.sim, b.start, b.grid(x_t), score=grad)
            r = out["log_r"].exp()
            n = r.shape[0]
            j = 1.0 - r.mean()
            g = None
            if grad:
                rd = r.detach()
                beta = (rd.sum() - rd) / (n - 1) if use_baseline else torch.zeros_like(rd)
                sf = (rd - beta) * out["log_p"] if score else torch.zeros_like(rd)
                surrogate = -(((r if pathwise else rd) + sf).sum() / n)
                surrogate.backward()
                g = x_t.grad.detach().double().cpu().numpy()
                self._grad_evals += 1
        rn = r.detach().double().cpu().numpy()
        alive = out["alive"].detach()
        info = dict(r=rn, alive=alive.cpu().numpy(), attackers_destroyed=out["attackers_destroyed"].detach(),
                    defenders_lost=out["defenders_lost"].detach())
        return float(j.detach()), g, info

    def evaluate(self, x: np.ndarray, grad: bool = False) -> tuple[np.ndarray, np.ndarray | None, list[dict]]:
        """(1,) J, dJ/dx (x's shape) when ``grad``, and the info row the optimiser records."""
        j, g, d = self.estimate(x, grad)
        n = len(d["r"])
        info = dict(objective=j, one_minus_q0=j, hazard=float(-math.log(max(1.0 - j, 1e-300))),
                    log10_hazard=float(math.log10(max(-math.log(max(1.0 - j, 1e-300)), 1e-300))),
                    p0_survival=float(d["alive"].mean()), p0_survival_rb=float(d["r"].mean()),
                    p0_se_rb=float(d["r"].std(ddof=1) / math.sqrt(n)),
                    attackers_destroyed=float(d["attackers_destroyed"].double().mean()),
                    defenders_lost=float(d["defenders_lost"].double().mean()))
        return np.array([j]), g, [info]

    def value(self, x: np.ndarray) -> tuple[float, dict[str, float]]:
        j, _, infos = self.evaluate(x)
        return float(j[0]), infos[0]

    def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray, dict[str, float]]:
        j, g, infos = self.evaluate(x, grad=True)
        return float(j[0]), g, infos[0]
