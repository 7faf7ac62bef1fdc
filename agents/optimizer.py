"""Open-loop optimisation of Bernstein defender trajectories (MODEL.md "Objective", "Open-loop ...").

Problem: over the free control points X = C[:, 2:] (C_0 = initial positions and C_1 = C_0 +
v_0 t_f / n fixed; v_0 = 0 in the scenarios) minimise

    J(X) = -log Q_0(t_f) + w_att * sum_i Q^A_i(t_f) + w_def * sum_k (1 - Q^D_k(t_f))

under P1, P2 or P3, subject to |A_j,c| <= u_max for every acceleration control point
A = n (n - 1) / t_f^2 * second differences of C (and |V_j,c| <= v_max / sqrt 3 for the velocity
control points when ``defender_max_speed`` is set: the box of half-width v_max / sqrt 3 lies inside
the ball |v| <= v_max, so the bound holds for all t). -log Q_0 (the accumulated hazard, the
simulator's ``hvu_log_q``) has the minimisers of the paper's cost 1 - Q_0(t_f) but a gradient
that does not vanish where Q_0 underflows; 1 - Q_0(t_f) is what is reported.

Method (why this one): **projected Adam in position control points**. Each iteration takes an
Adam step on X (an exact gradient from autograd through the simulator), then projects X
onto the feasible set in the Euclidean metric of the *position* control points. The constraint
set splits into 3 M independent polytopes (one per defender and coordinate); with C_0, C_1 fixed
the map x -> A is lower triangular and invertible, so the projection is the bounded least-squares
problem min_z ||L^{-1} z - (y + L^{-1} b)|| over the box |z| <= u_max, solved exactly by
``scipy.optimize.lsq_linear`` (BVLS); with a speed cap it is a small QP (SLSQP). The iterates
are therefore feasible at every iteration (the bound holds for all t, by the convex hull
property, not only on the grid), and steps are measured in position units as MODEL.md advises
(an Adam step of size lr moves each control point, hence the path, by at most about lr).
Full SLSQP over ~1000 variables would need many more objective evaluations per iteration; a
reparametrisation in acceleration control points satisfies the box trivially but is
ill-conditioned (double integration over t_f = 60 turns small steps into large displacements).

Starts: the stationary layout (its gradient is almost zero: Adam's normalisation still moves it,
but it rarely reaches the fight) and a heuristic guess: the best, by one forward rollout, of
rest-to-rest moves to points on the swarm's predictable approach path (walls across the axis)
and to shells around the HVU, each scaled so that its acceleration control points satisfy the
bound. The best iterate over all starts is returned.

Precision: float32 by default (the hazard is accumulated as a sum of log1p terms, which float32
holds to ~1e-6 relative; a float32 rollout is ~25 % faster); float64 is available (the
finite-difference test uses it).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import lsq_linear, minimize

from swarm_env import Rollout, Scenario, Simulator, initial_layout, load_scenario

from .bernstein import BernsteinTrajectory, basis, difference_matrix, rest_to_rest
from .trajectory import TrajectoryController

__all__ = [
    "OptimizeConfig",
    "OptimizeResult",
    "TrajectoryObjective",
    "TrajectoryProjection",
    "fit_move",
    "heuristic_guesses",
    "optimize_trajectories",
]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


# -- constraints ---------------------------------------------------------------------------------
class TrajectoryProjection:
    """Euclidean projection of the free control points onto the acceleration (and speed) box.

    Args:
        order: n. t_final: t_f. u_max: acceleration bound per component. v_max: speed cap or None.
        fixed: (M, 2, 3) the fixed control points C_0, C_1.
        margin: relative safety margin on the bounds (the projection is exact up to solver
            tolerance; the margin keeps rounding from landing a hair outside).
    """

    def __init__(self, order: int, t_final: float, u_max: float, v_max: float | None, fixed: np.ndarray,
                 margin: float = 1e-6) -> None:
        if order < 2:
            raise ValueError("order must be >= 2 (the first two control points are fixed)")
        n = order
        self.order, self.t_final = n, float(t_final)
        self.u_max = float(u_max) * (1.0 - margin)
        self.v_max = None if v_max is None else float(v_max) / math.sqrt(3.0) * (1.0 - margin)
        self.fixed = np.asarray(fixed, dtype=np.float64)
        d2 = difference_matrix(n, 2, t_final)  # (n - 1, n + 1)
        self.L = d2[:, 2:]  # lower triangular, invertible
        self.L_inv = np.linalg.inv(self.L)
        self.b = np.einsum("ij,mjc->mic", d2[:, :2], self.fixed)  # (M, n - 1, 3)
        d1 = difference_matrix(n, 1, t_final)  # (n, n + 1)
        self.G1, self.g1 = d1[:, 2:], np.einsum("ij,mjc->mic", d1[:, :2], self.fixed)

    def accel(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("ij,mjc->mic", self.L, x) + self.b

    def velocity(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("ij,mjc->mic", self.G1, x) + self.g1

    def violation(self, x: np.ndarray) -> float:
        """Largest excess of any control point over its bound (<= 0 when feasible)."""
        v = float(np.abs(self.accel(x)).max() - self.u_max / (1.0 - 1e-6))
        if self.v_max is not None:
            v = max(v, float(np.abs(self.velocity(x)).max() - self.v_max / (1.0 - 1e-6)))
        return v

    def __call__(self, y: np.ndarray) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        out = y.copy()
        acc = self.accel(y)
        vel = self.velocity(y) if self.v_max is not None else None
        m = y.shape[0]
        for k in range(m):
            for c in range(3):
                ok = np.all(np.abs(acc[k, :, c]) <= self.u_max)
                if vel is not None:
                    ok = ok and np.all(np.abs(vel[k, :, c]) <= self.v_max)
                if ok:
                    continue
                out[k, :, c] = self._project_one(y[k, :, c], k, c)
        return out

    def _project_one(self, y: np.ndarray, k: int, c: int) -> np.ndarray:
        b = self.b[k, :, c]
        if self.v_max is None:
            # x = L^{-1} (z - b): min || L^{-1} z - (y + L^{-1} b) || over |z| <= u_max (BVLS, exact)
            res = lsq_linear(self.L_inv, y + self.L_inv @ b, bounds=(-self.u_max, self.u_max), method="bvls",
                             tol=1e-12)
            z = np.clip(res.x, -self.u_max, self.u_max)
            return self.L_inv @ (z - b)
        g = self.g1[k, :, c]
        a_mat = np.vstack([self.L, -self.L, self.G1, -self.G1])
        a_vec = np.concatenate([self.u_max - b, self.u_max + b, self.v_max - g, self.v_max + g])
        res = minimize(lambda x: 0.5 * float((x - y) @ (x - y)), y, jac=lambda x: x - y, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x: a_vec - a_mat @ x, "jac": lambda x: -a_mat}],
                       options={"maxiter": 200, "ftol": 1e-14})
        x = res.x
        # a final feasibility guard: shrink towards the feasible rest point x0 (all C = C_1) if needed
        x0 = np.full_like(y, self.fixed[k, 1, c])
        for _ in range(60):
            if np.all(a_mat @ x <= a_vec + 1e-12):
                break
            x = x0 + 0.9 * (x - x0)
        return x


# -- objective -----------------------------------------------------------------------------------
class TrajectoryObjective:
    """J(X) of one layout under one deterministic mode, with its gradient through the simulator.

    Args:
        scenario: the scenario (its ``mode`` is overridden by ``mode``).
        mode: "P1", "P2" or "P3" (P0 is not differentiable).
        layout_seed: seed of the one initial layout optimised for (:func:`swarm_env.initial_layout`).
        order: Bernstein order n.
        dtype: "float32" or "float64".
        w_attackers, w_defenders: weights of sum Q^A(t_f) and of the defenders lost sum (1 - Q^D(t_f)).
    """

    def __init__(self, scenario: Scenario | str, mode: str = "P2", layout_seed: int = 0, order: int = 15,
                 dtype: str = "float32", w_attackers: float = 0.0, w_defenders: float = 0.0) -> None:
        sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
        if mode not in ("P1", "P2", "P3"):
            raise ValueError(f"mode must be P1, P2 or P3 for gradient-based optimisation, got {mode!r}")
        self.scenario = sc.replace(mode=mode)
        self.mode, self.order, self.layout_seed = mode, int(order), int(layout_seed)
        self.dtype = _DTYPES[dtype]
        self.w_attackers, self.w_defenders = float(w_attackers), float(w_defenders)
        self.sim = Simulator(self.scenario, batch_size=1, seed=layout_seed, dtype=self.dtype)
        att, dfd = initial_layout(self.scenario, layout_seed, dtype=torch.float64)
        self.attacker_pos, self.defender_pos = att, dfd
        n = self.order
        c0 = dfd.numpy()
        self.fixed = np.stack([c0, c0], axis=1)  # C_0 = C_1: defenders start at rest
        t = np.arange(self.scenario.n_steps + 1) * self.scenario.dt / self.scenario.t_final
        self._basis = torch.as_tensor(basis(n, np.clip(t, 0, 1)), dtype=self.dtype)
        self._fixed_t = torch.as_tensor(self.fixed, dtype=self.dtype)
        self.projection = TrajectoryProjection(n, self.scenario.t_final, self.scenario.defender_max_accel,
                                               self.scenario.defender_max_speed, self.fixed)
        self.n_evals = 0

    @property
    def free_shape(self) -> tuple[int, int, int]:
        return (self.scenario.n_defenders, self.order - 1, 3)

    def stationary_free(self) -> np.ndarray:
        return np.repeat(self.fixed[:, :1], self.order - 1, axis=1)

    def control_points(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
        return np.concatenate([self.fixed, x.astype(np.float64)], axis=1)

    def trajectory(self, x: np.ndarray, **meta: Any) -> BernsteinTrajectory:
        info = dict(scenario=self.scenario.name, layout_seed=self.layout_seed, mode=self.mode, order=self.order,
                    u_max=self.scenario.defender_max_accel, v_max=self.scenario.defender_max_speed)
        info.update(meta)
        return BernsteinTrajectory(torch.as_tensor(self.control_points(x)), self.scenario.t_final, info)

    def _grid(self, x_t: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self._fixed_t, x_t], dim=1)
        return torch.einsum("tj,mjc->tmc", self._basis, c)

    def _run(self, x_t: torch.Tensor, record: bool = False) -> Rollout:
        self.sim.reset(attacker_pos=self.attacker_pos, defender_pos=self.defender_pos)
        ctrl = TrajectoryController(self._grid(x_t), check_start=False)
        self.n_evals += 1
        return self.sim.rollout(ctrl, record_positions=record)

    def _loss(self, h: Rollout) -> torch.Tensor:
        loss = -h.hvu_log_q[-1, 0]
        if self.w_attackers:
            loss = loss + self.w_attackers * h.attacker_q[-1, 0].sum()
        if self.w_defenders:
            loss = loss + self.w_defenders * (1.0 - h.defender_q[-1, 0]).sum()
        return loss

    @staticmethod
    def _info(h: Rollout, loss: float) -> dict[str, float]:
        h = Rollout(**{k: (v.detach() if isinstance(v, torch.Tensor) else v) for k, v in vars(h).items()})
        log_q = float(h.hvu_log_q[-1, 0])
        return dict(objective=loss, hazard=-log_q, one_minus_q0=float(-math.expm1(log_q)),
                    attackers_destroyed=float((1 - h.attacker_q[-1, 0]).sum()),
                    defenders_lost=float((1 - h.defender_q[-1, 0]).sum()))

    def value(self, x: np.ndarray) -> tuple[float, dict[str, float]]:
        """J(x) by one forward rollout (no gradient)."""
        with torch.no_grad():
            h = self._run(torch.as_tensor(x, dtype=self.dtype))
            loss = float(self._loss(h))
        return loss, self._info(h, loss)

    def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray, dict[str, float]]:
        """J(x) and dJ/dx (same shape as x, float64) by reverse-mode autograd through the rollout."""
        x_t = torch.as_tensor(np.asarray(x), dtype=self.dtype).clone().requires_grad_(True)
        h = self._run(x_t)
        loss_t = self._loss(h)
        loss_t.backward()
        loss = float(loss_t.detach())
        g = x_t.grad.detach().double().numpy()
        return loss, g, self._info(h, loss)

    def rollout(self, x: np.ndarray, mode: str | None = None) -> Rollout:
        """A recorded rollout of x (optionally in another deterministic mode), for figures."""
        sim = self.sim if mode in (None, self.mode) else Simulator(self.scenario, 1, seed=self.layout_seed,
                                                                  dtype=self.dtype, mode=mode)
        with torch.no_grad():
            sim.reset(attacker_pos=self.attacker_pos, defender_pos=self.defender_pos)
            return sim.rollout(TrajectoryController(self._grid(torch.as_tensor(x, dtype=self.dtype)), check_start=False),
                               record_positions=True)


# -- initial guesses -----------------------------------------------------------------------------
def fit_move(start: np.ndarray, end: np.ndarray, order: int, t_final: float, u_max: float,
             arrive: int | None = None, v_max: float | None = None) -> np.ndarray:
    """Rest-to-rest control points (M, n + 1, 3) towards ``end``, shortened until feasible.

    The acceleration control points of :func:`rest_to_rest` are linear in the displacement, so
    the displacement of each defender is scaled by min(1, 0.98 u_max / max |A|) (and likewise for
    the speed cap): the move goes as far towards the target as the bound allows.
    """
    start = np.asarray(start, dtype=np.float64)
    end = np.asarray(end, dtype=np.float64)
    c = rest_to_rest(start, end, order, arrive)
    acc = np.abs(np.einsum("ij,mjc->mic", difference_matrix(order, 2, t_final), c)).max(axis=(1, 2))
    scale = np.minimum(1.0, 0.98 * u_max / np.maximum(acc, 1e-300))
    if v_max is not None:
        vel = np.abs(np.einsum("ij,mjc->mic", difference_matrix(order, 1, t_final), c)).max(axis=(1, 2))
        scale = np.minimum(scale, 0.98 * v_max / math.sqrt(3.0) / np.maximum(vel, 1e-300))
    return rest_to_rest(start, start + scale[:, None] * (end - start), order, arrive)


def heuristic_guesses(scenario: Scenario, defender_pos: np.ndarray, order: int) -> list[tuple[str, np.ndarray]]:
    """Feasible rest-to-rest candidates (name, control points (M, n + 1, 3)) on the swarm's path.

    Without defenders the swarm heads straight for the HVU along ``attacker_direction`` at about
    K / b, so it is predictable: candidates are walls across that axis at several distances
    (each defender keeps a scaled copy of its lateral offset) and shells around the HVU (each
    defender moves radially), arriving early (about n/2 of t_f) or late.
    """
    sc = scenario
    h = np.asarray(sc.hvu_pos, dtype=np.float64)
    axis = np.asarray(sc.attacker_direction, dtype=np.float64)
    axis /= np.linalg.norm(axis)
    p = np.asarray(defender_pos, dtype=np.float64)
    rel = p - h
    along = rel @ axis
    lateral = rel - along[:, None] * axis
    dirs = rel / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-9)
    out: list[tuple[str, np.ndarray]] = []
    fit = lambda end, arrive: fit_move(p, end, order, sc.t_final, sc.defender_max_accel, arrive,  # noqa: E731
                                       sc.defender_max_speed)
    for arrive in (max(3, order // 2), order):
        for d in (6.0, 10.0, 16.0, 22.0):
            for f in (0.5, 0.8):
                out.append((f"wall d={d:g} lateral={f:g} arrive={arrive}", fit(h + d * axis + f * lateral, arrive)))
        for r in (2.0, 3.0, 4.5):
            out.append((f"shell r={r:g} arrive={arrive}", fit(h + r * dirs, arrive)))
    return out


# -- the optimiser -------------------------------------------------------------------------------
@dataclass
class OptimizeConfig:
    """Settings of :func:`optimize_trajectories` (all written to the run folder)."""

    scenario: str = "paper_100v25"
    mode: str = "P2"
    order: int = 15
    layout_seed: int = 0
    iters: int = 100  # Adam iterations from the heuristic start
    stationary_iters: int = 10  # Adam iterations from the stationary start
    starts: tuple[str, ...] = ("heuristic", "stationary")
    lr: float = 0.3  # initial step in position units (cosine decay to lr_final)
    lr_final: float = 0.03
    w_attackers: float = 0.0
    w_defenders: float = 0.0
    dtype: str = "float32"
    checkpoint_every: int = 5
    time_limit: float | None = None  # seconds for the whole run (iterations stop, results are written)
    overrides: dict[str, Any] = field(default_factory=dict)  # scenario field overrides


@dataclass
class OptimizeResult:
    trajectory: BernsteinTrajectory
    x: np.ndarray
    info: dict[str, float]
    starts: list[dict[str, Any]]
    history: list[dict[str, Any]]
    objective: TrajectoryObjective
    wall_s: float


def _lr(cfg: OptimizeConfig, it: int, total: int) -> float:
    frac = it / max(1, total - 1)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * min(1.0, frac)))


def optimize_trajectories(cfg: OptimizeConfig, checkpoint: str | Path | None = None, resume: bool = False,
                          progress: bool = True, log: Callable[[str], None] | None = None) -> OptimizeResult:
    """Projected Adam over the free control points from each start; the best iterate wins.

    Args:
        cfg: the settings.
        checkpoint: file to write the optimiser state to every ``cfg.checkpoint_every`` iterations.
        resume: continue from ``checkpoint`` when it exists (same settings assumed).
        progress: show a tqdm bar with the objective and 1 - Q_0(t_f).
        log: where to send one-line messages (default: nothing).
    """
    from tqdm.auto import tqdm

    say = log or (lambda s: None)
    t_start = time.perf_counter()
    sc = load_scenario(cfg.scenario, **cfg.overrides)
    obj = TrajectoryObjective(sc, cfg.mode, cfg.layout_seed, cfg.order, cfg.dtype, cfg.w_attackers, cfg.w_defenders)
    proj = obj.projection

    state: dict[str, Any] = dict(start_idx=0, it=0, x=None, m=None, v=None, best=None, starts=[], history=[],
                                 start_best=None, elapsed=0.0)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if resume and ckpt is not None and ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        say(f"resumed from {ckpt}: start {state['start_idx']}, iteration {state['it']}")
    elapsed0 = float(state.get("elapsed", 0.0))

    def save_ckpt() -> None:
        if ckpt is None:
            return
        import io

        from train.runs import atomic_write_bytes

        state["elapsed"] = elapsed0 + time.perf_counter() - t_start
        buf = io.BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(ckpt, buf.getvalue())

    def out_of_time() -> bool:
        return cfg.time_limit is not None and elapsed0 + time.perf_counter() - t_start > cfg.time_limit

    while state["start_idx"] < len(cfg.starts):
        start = cfg.starts[state["start_idx"]]
        total = cfg.iters if start != "stationary" else cfg.stationary_iters
        if state["x"] is None:  # fresh start
            if start == "stationary":
                x0, label = obj.stationary_free(), "stationary"
            elif start == "heuristic":
                best_c, best_v, label = None, math.inf, ""
                for name, c in heuristic_guesses(obj.scenario, obj.defender_pos.numpy(), cfg.order):
                    v, _ = obj.value(c[:, 2:])
                    say(f"  guess {name}: J = {v:.4g}")
                    if v < best_v:
                        best_c, best_v, label = c, v, name
                x0 = best_c[:, 2:]
            else:
                raise ValueError(f"unknown start {start!r}: use 'heuristic' or 'stationary'")
            x0 = proj(x0)
            v0, info0 = obj.value(x0)
            state.update(x=x0, m=np.zeros_like(x0), v=np.zeros_like(x0), it=0,
                         start_best=dict(x=x0.copy(), loss=v0, info=info0, it=0), start_label=label,
                         start_info=info0)
            say(f"start {start} ({label}): J = {v0:.4g}, 1 - Q0 = {info0['one_minus_q0']:.4g}")
        bar = tqdm(total=total, initial=state["it"], desc=f"optimise [{start}]", disable=not progress, leave=True)
        b1, b2, eps = 0.9, 0.999, 1e-12
        while state["it"] < total and not out_of_time():
            it = state["it"]
            loss, g, info = obj.value_and_grad(state["x"])
            if not np.isfinite(loss) or not np.all(np.isfinite(g)):
                say(f"non-finite objective or gradient at iteration {it}: stopping this start")
                break
            if loss < state["start_best"]["loss"]:
                state["start_best"] = dict(x=state["x"].copy(), loss=loss, info=info, it=it)
            state["history"].append(dict(start=start, it=it, **info, time=elapsed0 + time.perf_counter() - t_start))
            m = b1 * state["m"] + (1 - b1) * g
            v = b2 * state["v"] + (1 - b2) * g * g
            mh, vh = m / (1 - b1 ** (it + 1)), v / (1 - b2 ** (it + 1))
            step = _lr(cfg, it, total) * mh / (np.sqrt(vh) + eps * (1 + np.sqrt(vh).max()))
            state.update(x=proj(state["x"] - step), m=m, v=v, it=it + 1)
            bar.set_postfix(J=f"{loss:.4g}", one_minus_q0=f"{info['one_minus_q0']:.4g}")
            bar.update(1)
            if (it + 1) % max(1, cfg.checkpoint_every) == 0:
                save_ckpt()
        bar.close()
        # the last iterate has not been evaluated yet
        v_last, info_last = obj.value(state["x"])
        if v_last < state["start_best"]["loss"]:
            state["start_best"] = dict(x=state["x"].copy(), loss=v_last, info=info_last, it=state["it"])
        sb = state["start_best"]
        state["starts"].append(dict(start=start, guess=state.get("start_label", ""), iterations=state["it"],
                                    initial=state["start_info"], best=sb["info"], best_iteration=sb["it"]))
        if state["best"] is None or sb["loss"] < state["best"]["loss"]:
            state["best"] = dict(sb, start=start)
        say(f"start {start}: best J = {sb['loss']:.4g}, 1 - Q0 = {sb['info']['one_minus_q0']:.4g}")
        state.update(start_idx=state["start_idx"] + 1, x=None, m=None, v=None, it=0)
        save_ckpt()
        if out_of_time():
            say("time limit reached")
            break

    best = state["best"]
    if best is None:
        raise RuntimeError("no start completed: raise the time limit")
    assert proj.violation(best["x"]) <= 1e-9, "best iterate violates the acceleration bound"
    traj = obj.trajectory(best["x"], objective=best["loss"], one_minus_q0=best["info"]["one_minus_q0"],
                          start=best["start"], config=asdict(cfg))
    return OptimizeResult(traj, best["x"], best["info"], state["starts"], state["history"], obj,
                          elapsed0 + time.perf_counter() - t_start)
