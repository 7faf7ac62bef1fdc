"""The objective J of plans under a deterministic mode, with its gradient through the simulator."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields, replace
from typing import Any

import numpy as np
import torch

from swarm_env import Rollout, Scenario, SimState, Simulator, layout_set, load_scenario
from swarm_env.sim.kernels import log1mexp_of_log

from ..bernstein import BernsteinTrajectory, basis
from .projection import TrajectoryProjection

__all__ = ["DEFAULT_W_ATTACKERS", "DTYPES", "OBJECTIVES", "TrajectoryObjective", "all_flags_alive", "check_dtype",
           "check_mode", "log_hazard_objective", "log_hazard_terms"]

DTYPES = {"float32": torch.float32, "float64": torch.float64}
OBJECTIVES = ("log_hazard", "hazard")
# the attackers' weight when none is given: -log D under log_hazard (see the module docstring),
# none under the previous objective
DEFAULT_W_ATTACKERS = {"log_hazard": 1.0, "hazard": 0.0}


def log_hazard_terms(log_h0: torch.Tensor, attacker_log_hazard: torch.Tensor, log_q_att0: torch.Tensor,
                     lost: torch.Tensor) -> dict[str, torch.Tensor]:
    """The pieces of the ``log_hazard`` J per engagement, each (B,): ``log_h0``, ``log_d``, ``lost``.

    Args:
        log_h0: (B,) log of the HVU's accumulated hazard (``Rollout.hvu_log_hazard[-1]``).
        attacker_log_hazard: (B, N) log of each attacker's accumulated hazard.
        log_q_att0: (B, N) log Q^A_i at the start (-1e30 for an attacker already destroyed).
        lost: (B,) defender Q lost, sum_k (Q^D_k(t_0) - Q^D_k(t_f)).
    """
    log_d = torch.logsumexp(log_q_att0 + log1mexp_of_log(attacker_log_hazard), -1)
    return dict(log_h0=log_h0, log_d=log_d, lost=lost)


def log_hazard_objective(terms: dict[str, torch.Tensor], w_attackers: float, w_defenders: float) -> torch.Tensor:
    """(B,) J = log H_0 - w_att log D + w_def * lost of each engagement (:func:`log_hazard_terms`)."""
    return terms["log_h0"] - w_attackers * terms["log_d"] + w_defenders * terms["lost"]


class TrajectoryObjective:
    """J of plans under one deterministic mode, with its gradient through the simulator, batched.

    The plans start from B engagement states at one time t_r (t = 0 for ``swarm optimize``) and
    span the rest of the engagement, [t_r, t_f]. ``shared=True``: one plan for every engagement
    (the defenders start from the same place in all of them; the objective aggregates over the
    batch: the robust plan over K attacker layouts); ``shared=False``: one plan per engagement
    (independent problems solved together: their objectives are summed, so each plan's gradient
    is its own problem's).

    Args:
        scenario: the scenario (its ``mode`` is overridden by ``mode``).
        mode: "P1", "P2" or "P3" (P0 is not differentiable).
        layout_seed: seed of the layout optimised for (:func:`swarm_env.initial_layout`): the
            defenders' deployment and, unless ``attacker_layouts`` is given, the attackers'.
        order: Bernstein order n.
        dtype: "float32" or "float64".
        w_attackers: weight of the attackers' term (None: the objective's default, 1 for
            ``log_hazard``, 0 for ``hazard``); w_defenders: weight of the defenders lost.
        objective: "log_hazard" or "hazard" (module docstring).
        attacker_layouts: seeds of K attacker layouts, all against the defenders of
            ``layout_seed`` (a robust plan when ``shared``).
        shared: one plan for the whole batch (default) or one per engagement.
    """

    def __init__(self, scenario: Scenario | str, mode: str = "P2", layout_seed: int = 0, order: int = 15,
                 dtype: str = "float32", w_attackers: float | None = None, w_defenders: float = 0.0,
                 objective: str = "log_hazard", *, attacker_layouts: Sequence[int] | None = None,
                 shared: bool = True) -> None:
        sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
        sc = check_mode(sc, mode)
        seeds = [int(layout_seed)] if attacker_layouts is None else [int(s) for s in attacker_layouts]
        if not seeds:
            raise ValueError("attacker_layouts: give at least one layout seed")
        both, dfd = layout_set(sc, layout_seed, [int(layout_seed), *seeds], dtype=torch.float64)
        att, atts = both[0], both[1:]  # the nominal attackers, and the batch's
        sim = Simulator(sc, batch_size=len(seeds), seed=layout_seed, dtype=DTYPES[check_dtype(dtype)])
        state = sim.reset(attacker_pos=atts, defender_pos=dfd)
        self._setup(sim, state, order, w_attackers, w_defenders, objective, shared)
        self.layout_seed, self.attacker_layouts = int(layout_seed), seeds
        self.attacker_pos, self.defender_pos = att, dfd

    @classmethod
    def from_state(cls, scenario: Scenario, state: SimState, mode: str = "P2", order: int = 15,
                   dtype: torch.dtype = torch.float32, w_attackers: float | None = None, w_defenders: float = 0.0,
                   objective: str = "log_hazard", shared: bool = False,
                   window: float | None = None) -> TrajectoryObjective:
        """Plans from measured engagement states (all at the same step), one per engagement.

        P0 states enter as they are: their alive flags are Q in {0, 1}, which P1-P3 read as
        "destroyed" (Q = 0 gives c = e = 0: no force, no fire) or "intact". ``window``: the
        plans span the rest of the engagement, but the objective is evaluated over the next
        ``window`` seconds only (a prediction horizon; None: to t_final).
        """
        sc = check_mode(scenario, mode)
        steps = state.step
        if bool((steps != steps[0]).any()):
            raise ValueError("from_state: every engagement must be at the same step")
        b = state.attacker_pos.shape[0]
        sim = Simulator(sc, batch_size=b, seed=0, dtype=dtype, device=state.attacker_pos.device)
        st = SimState(**{f.name: getattr(state, f.name).detach().to(dtype) if getattr(state, f.name).is_floating_point()
                         else getattr(state, f.name).detach() for f in fields(state)})
        if mode != "P3":  # P3 reads the flags as its own threshold indicators
            st = all_flags_alive(st)
        sim.set_state(st)
        obj = cls.__new__(cls)
        obj._setup(sim, st, order, w_attackers, w_defenders, objective, shared, window)
        obj.layout_seed, obj.attacker_layouts = None, None
        obj.attacker_pos, obj.defender_pos = st.attacker_pos.double(), st.defender_pos.double()
        return obj

    def _setup(self, sim: Simulator, state: SimState, order: int, w_attackers: float | None, w_defenders: float,
               objective: str, shared: bool, window: float | None = None) -> None:
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        self.sim, self.start, self.scenario = sim, state, sim.scenario
        self.mode, self.order, self.objective, self.shared = sim.mode, int(order), objective, bool(shared)
        self.dtype = sim.dtype
        w_att = DEFAULT_W_ATTACKERS[objective] if w_attackers is None else w_attackers
        for name, w in (("w_attackers", w_att), ("w_defenders", w_defenders)):
            if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {w!r}")
        self.w_attackers, self.w_defenders = float(w_att), float(w_defenders)
        sc, n = self.scenario, self.order
        k0 = int(state.step[0])
        self.start_step, self.n_steps = k0, sc.n_steps - k0
        if self.n_steps < 1:
            raise ValueError("no time left to plan for: the engagements are at t_final")
        self.t_start = k0 * sc.dt
        self.horizon = sc.t_final - self.t_start
        pos = state.defender_pos.detach().double().cpu().numpy()  # (B, M, 3)
        vel = state.defender_vel.detach().double().cpu().numpy()
        fixed = np.stack([pos, pos + vel * (self.horizon / n)], axis=2)  # (B, M, 2, 3): C_0, C_1
        if self.shared:
            if not np.allclose(fixed, fixed[:1], atol=1e-9):
                raise ValueError("a shared plan needs the defenders to start alike in every engagement")
            fixed = fixed[0]
        self.fixed = fixed
        # the steps the objective looks at: all that remain, or a prediction window
        self.n_eval_steps = self.n_steps if window is None else max(1, min(self.n_steps, round(window / sc.dt)))
        tau = (np.arange(self.n_eval_steps + 1) * sc.dt) / self.horizon
        self._basis = torch.as_tensor(basis(n, np.clip(tau, 0, 1)), dtype=self.dtype, device=sim.device)
        self._fixed_t = torch.as_tensor(fixed, dtype=self.dtype, device=sim.device)
        self.projection = TrajectoryProjection(n, self.horizon, sc.defender_max_accel, sc.defender_max_speed, fixed)
        q_att = state.attacker_q.detach()
        self._log_q_att0 = torch.where(q_att > 0, q_att.clamp(min=1e-300).log(), -1e30)
        self._q_def0 = state.defender_q.detach()
        self._active = state.hvu_q.detach() > 0  # a destroyed HVU has nothing left to protect
        self.n_evals = 0

    # -- shapes and conversions ------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.sim.batch_size

    @property
    def n_problems(self) -> int:
        return 1 if self.shared else self.batch_size

    @property
    def free_shape(self) -> tuple[int, ...]:
        m = self.scenario.n_defenders
        return (m, self.order - 1, 3) if self.shared else (self.batch_size, m, self.order - 1, 3)

    def stationary_free(self) -> np.ndarray:
        """Every free control point at C_1 (at rest: the defenders stay put)."""
        return np.repeat(self.fixed[..., 1:2, :], self.order - 1, axis=-2)

    def control_points(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
        return np.concatenate([self.fixed, x.astype(np.float64)], axis=-2)

    def trajectory(self, x: np.ndarray, **meta: Any) -> BernsteinTrajectory:
        """The (shared) plan as a file-ready trajectory (plans from t = 0 only)."""
        if not self.shared or self.start_step != 0:
            raise ValueError("trajectory(): only a shared plan from t = 0 is a BernsteinTrajectory")
        info = dict(scenario=self.scenario.name, layout_seed=self.layout_seed, mode=self.mode, order=self.order,
                    u_max=self.scenario.defender_max_accel, v_max=self.scenario.defender_max_speed,
                    objective=self.objective)
        if self.attacker_layouts is not None and self.attacker_layouts != [self.layout_seed]:
            info["attacker_layouts"] = list(self.attacker_layouts)
        info.update(getattr(self, "plan_meta", None) or {})  # e.g. the task draw a plan is for
        info.update(meta)
        return BernsteinTrajectory(torch.as_tensor(self.control_points(x)), self.scenario.t_final, info)

    def grid(self, x_t: torch.Tensor) -> torch.Tensor:
        """Positions on the remaining step grid: (T+1, M, 3) shared, (T+1, B, M, 3) per engagement."""
        c = torch.cat([self._fixed_t, x_t], dim=-2)
        return torch.einsum("tj,...mjc->t...mc", self._basis, c)

    def _run(self, x_t: torch.Tensor, record: bool = False, sim: Simulator | None = None) -> Rollout:
        sim = sim or self.sim
        sim.set_state(self.start)
        self.n_evals += 1
        return sim.rollout(defender_pos=self.grid(x_t), record_positions=record,
                           log_hazard=self.objective == "log_hazard" and sim.mode != "P0")

    # -- the objective ---------------------------------------------------------------------------
    def _terms(self, h: Rollout) -> dict[str, torch.Tensor]:
        """Per-engagement pieces of J, each (B,)."""
        lost = (self._q_def0 - h.defender_q[-1]).sum(-1)
        if self.objective == "log_hazard":
            return log_hazard_terms(h.hvu_log_hazard[-1], h.attacker_log_hazard, self._log_q_att0, lost)
        return dict(h0=h.hvu_log_q[0] - h.hvu_log_q[-1], survivors=h.attacker_q[-1].sum(-1), lost=lost)

    def _losses(self, h: Rollout) -> torch.Tensor:
        """(P,) objective of each problem (P = 1 shared, B per engagement)."""
        t = self._terms(h)
        act = self._active
        if self.objective == "log_hazard":
            if self.shared:  # robust: log of the mean hazard, log of the mean kills, mean losses
                k = math.log(max(1, int(act.sum())))
                lh = torch.logsumexp(torch.where(act, t["log_h0"], -1e30), 0) - k
                ld = torch.logsumexp(torch.where(act, t["log_d"], -1e30), 0) - k
                return (lh - self.w_attackers * ld + self.w_defenders * (t["lost"] * act).sum() / max(1, int(act.sum())))[None]
            j = log_hazard_objective(t, self.w_attackers, self.w_defenders)
        else:
            j = t["h0"] + self.w_attackers * t["survivors"] + self.w_defenders * t["lost"]
            if self.shared:
                return ((j * act).sum() / max(1, int(act.sum())))[None]
        return torch.where(act, j, 0.0)

    def _infos(self, h: Rollout, losses: np.ndarray) -> list[dict[str, float]]:
        with torch.no_grad():
            t = {k: v.detach().double().cpu() for k, v in self._terms(h).items()}
            if self.objective == "log_hazard":
                log_h = t["log_h0"]
            else:
                log_h = torch.log(t["h0"].clamp(min=1e-300))
            haz = log_h.exp()
            one_minus_q0 = -torch.expm1(-haz)
            destroyed = (self.start.attacker_q.double().cpu() - h.attacker_q[-1].detach().double().cpu()).sum(-1)
            lost = t["lost"]
        rows = [dict(hazard=float(haz[b]), log10_hazard=float(log_h[b]) / math.log(10.0),
                     one_minus_q0=float(one_minus_q0[b]), attackers_destroyed=float(destroyed[b]),
                     defenders_lost=float(lost[b])) for b in range(self.batch_size)]
        if self.shared:  # the mean over the layouts (all of them, the destroyed-HVU ones included)
            mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            mean["log10_hazard"] = float(torch.logsumexp(log_h, 0) - math.log(len(rows))) / math.log(10.0)
            rows = [mean]
        for r, v in zip(rows, losses):
            r["objective"] = float(v)
        return rows

    def evaluate(self, x: np.ndarray, grad: bool = False) -> tuple[np.ndarray, np.ndarray | None, list[dict]]:
        """J of each problem (P,), dJ/dx (x's shape, float64) when ``grad``, and per-problem infos."""
        if grad:  # enable_grad: a controller re-planning inside an evaluation's no_grad rollout
            with torch.enable_grad():
                x_t = torch.as_tensor(np.asarray(x), dtype=self.dtype, device=self.sim.device).clone().requires_grad_(True)
                h = self._run(x_t)
                losses = self._losses(h)
                losses.sum().backward()
            g = x_t.grad.detach().double().cpu().numpy()
        else:
            with torch.no_grad():
                h = self._run(torch.as_tensor(np.asarray(x), dtype=self.dtype, device=self.sim.device))
                losses = self._losses(h)
            g = None
        j = losses.detach().double().cpu().numpy()
        return j, g, self._infos(h, j)

    def value(self, x: np.ndarray) -> tuple[float, dict[str, float]]:
        """J(x) by one forward rollout (no gradient): the sum over problems, and the first's info."""
        j, _, infos = self.evaluate(x)
        return float(j.sum()), infos[0]

    def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray, dict[str, float]]:
        """J(x) and dJ/dx (same shape as x, float64) by reverse-mode autograd through the rollout."""
        j, g, infos = self.evaluate(x, grad=True)
        return float(j.sum()), g, infos[0]

    def rollout(self, x: np.ndarray, mode: str | None = None) -> Rollout:
        """A recorded rollout of x (optionally in another deterministic mode), for figures."""
        sim = self.sim if mode in (None, self.mode) else Simulator(self.scenario, self.batch_size, seed=0,
                                                                  dtype=self.dtype, mode=mode)
        with torch.no_grad():
            return self._run(torch.as_tensor(x, dtype=self.dtype), record=True, sim=sim)


def all_flags_alive(state: SimState) -> SimState:
    """``state`` with every alive flag true: how P1 and P2 read a measured (e.g. P0) state.

    In P1 and P2 the alive flags stay true and Q says who is destroyed (Q = 0 gives c = e = 0);
    a P0 state's flags are already its Q in {0, 1}.
    """
    return replace(state, attacker_alive=torch.ones_like(state.attacker_alive),
                   defender_alive=torch.ones_like(state.defender_alive), hvu_alive=torch.ones_like(state.hvu_alive))


def check_mode(sc: Scenario, mode: str) -> Scenario:
    if mode not in ("P1", "P2", "P3"):
        raise ValueError(f"mode must be P1, P2 or P3 for gradient-based optimisation, got {mode!r}")
    return sc.replace(mode=mode)


def check_dtype(dtype: str) -> str:
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    return dtype

