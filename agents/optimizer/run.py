"""Optimisation runs: ``swarm optimize``'s (settings, checkpoints, starts) and the per-layout baselines."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from swarm_env import Scenario, load_scenario
from swarm_env.sim.rng import training_layout_seeds

from ..bernstein import BernsteinTrajectory
from .guesses import best_guess
from .loop import AdamState, adam_iterations
from .objective import OBJECTIVES, TrajectoryObjective, check_dtype

__all__ = ["OptimizeConfig", "OptimizeResult", "build_objective", "load_checkpoint", "optimize_layouts",
           "optimize_trajectories", "save_checkpoint"]


def optimize_layouts(scenario: Scenario | str, attacker_layouts: Sequence[int], *, mode: str = "P2",
                     layout_seed: int = 0, order: int = 15, iters: int = 60, lr: float = 0.3, lr_final: float = 0.03,
                     objective: str = "log_hazard", w_attackers: float | None = None, w_defenders: float = 0.0,
                     dtype: str = "float32", progress: bool = False) -> dict[str, Any]:
    """One plan per attacker layout, all optimised together (independent problems, one batch).

    The per-layout open-loop baseline of the held-out comparisons: each layout's best heuristic
    guess, then ``iters`` projected-Adam iterations of the one loop. Returns ``control_points``
    (L, M, n + 1, 3), per-layout ``infos``, ``wall_s`` and ``wall_s_per_layout``.
    """
    t0 = time.perf_counter()
    sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    obj = TrajectoryObjective(sc, mode, layout_seed, order, dtype, w_attackers, w_defenders, objective,
                              attacker_layouts=list(attacker_layouts), shared=False)
    x0, labels = best_guess(obj)
    j0, _, info0 = obj.evaluate(x0)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iters, desc=f"optimise {len(attacker_layouts)} layouts", leave=True)
    st = adam_iterations(obj, AdamState.start(x0, j0, info0), iters, lr, lr_final,
                         on_iteration=(lambda s, loss, info: bar.update(1)) if bar is not None else None)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    return dict(control_points=obj.control_points(st.best_x), infos=st.best_info, guesses=labels,
                initial=info0, wall_s=wall, wall_s_per_layout=wall / len(attacker_layouts),
                layouts=list(attacker_layouts), layout_seed=layout_seed, mode=mode, order=order)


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
    objective: str = "log_hazard"  # or "hazard" (the module docstring says why)
    w_attackers: float | None = None  # None: the objective's default (log_hazard 1, hazard 0)
    w_defenders: float = 0.0
    layouts: int = 1  # K > 1: one robust plan for K attacker layouts (training_layout_seeds)
    dtype: str = "float32"
    checkpoint_every: int = 5
    time_limit: float | None = None  # seconds for the whole run (iterations stop, results are written)
    overrides: dict[str, Any] = field(default_factory=dict)  # scenario field overrides

    def __post_init__(self) -> None:
        self.starts = tuple(self.starts)
        for name in ("order", "layout_seed", "iters", "stationary_iters", "layouts", "checkpoint_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        for name, lo in (("iters", 0), ("stationary_iters", 0), ("layout_seed", 0), ("layouts", 1),
                         ("checkpoint_every", 1), ("order", 3)):
            if getattr(self, name) < lo:
                raise ValueError(f"{name} must be >= {lo}, got {getattr(self, name)!r}")
        for name in ("lr", "lr_final"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.time_limit is not None and not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ValueError(f"time_limit must be a positive number of seconds or None, got {self.time_limit!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        for name in ("w_attackers", "w_defenders"):
            w = getattr(self, name)
            if w is not None and not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {w!r}")
        if not self.starts:
            raise ValueError("starts: give at least one of 'heuristic', 'stationary'")
        bad = [s for s in self.starts if s not in ("heuristic", "stationary")]
        if bad:
            raise ValueError(f"starts: unknown start(s) {bad}: use 'heuristic' and/or 'stationary'")
        check_dtype(self.dtype)
        if self.mode not in ("P1", "P2", "P3"):
            raise ValueError(f"mode must be P1, P2 or P3 for gradient-based optimisation, got {self.mode!r}")

    def problem(self) -> dict[str, Any]:
        """The fields that define the problem and its iterates (what a checkpoint must match)."""
        skip = {"checkpoint_every", "time_limit"}
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if k not in skip}


@dataclass
class OptimizeResult:
    trajectory: BernsteinTrajectory
    x: np.ndarray
    info: dict[str, float]
    starts: list[dict[str, Any]]
    history: list[dict[str, Any]]
    objective: TrajectoryObjective
    wall_s: float


def build_objective(cfg: OptimizeConfig) -> TrajectoryObjective:
    """The objective ``cfg`` describes (robust over ``cfg.layouts`` attacker layouts when K > 1)."""
    sc = load_scenario(cfg.scenario, **cfg.overrides)
    layouts = None
    if cfg.layouts > 1:  # the nominal layout and K - 1 sampled ones (never the held-out seeds)
        layouts = [cfg.layout_seed, *training_layout_seeds(cfg.layouts - 1, offset=cfg.layout_seed)]
    return TrajectoryObjective(sc, cfg.mode, cfg.layout_seed, cfg.order, cfg.dtype, cfg.w_attackers, cfg.w_defenders,
                               cfg.objective, attacker_layouts=layouts, shared=True)


# -- checkpoints: tensors, JSON-like values, loaded with weights_only=True (no code runs) ----------
def _to_saved(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(o))
    if isinstance(o, dict):
        return {k: _to_saved(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_to_saved(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def _from_saved(o: Any) -> Any:
    if isinstance(o, torch.Tensor):
        return o.numpy()
    if isinstance(o, dict):
        return {k: _from_saved(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_from_saved(v) for v in o]
    return o


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    import io

    from swarm_env.files import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(_to_saved(state), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, problem: dict[str, Any]) -> dict[str, Any]:
    """The optimiser state in ``path``, refusing a file made for another problem (fields named)."""
    try:
        state = _from_saved(torch.load(path, weights_only=True, map_location="cpu"))
    except Exception as exc:  # a corrupt, truncated or foreign file
        raise ValueError(f"{path}: not a readable optimiser checkpoint ({type(exc).__name__}: {exc}); "
                         "delete it to start afresh") from None
    if not isinstance(state, dict) or "problem" not in state:
        raise ValueError(f"{path}: not an optimiser checkpoint of this version (no 'problem'); delete it to start afresh")
    saved = state["problem"]
    diff = sorted(k for k in set(saved) | set(problem) if _canon(saved.get(k)) != _canon(problem.get(k)))
    if diff:
        items = ", ".join(f"{k}: checkpoint {saved.get(k)!r}, now {problem.get(k)!r}" for k in diff)
        raise ValueError(f"{path} was made for another problem ({items}): resume with the same settings, "
                         "or use a fresh --out")
    return state


def _canon(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_canon(x) for x in v]
    if isinstance(v, dict):
        return {k: _canon(x) for k, x in sorted(v.items())}
    return v


def optimize_trajectories(cfg: OptimizeConfig, checkpoint: str | Path | None = None, resume: bool = False,
                          progress: bool = True, log: Callable[[str], None] | None = None) -> OptimizeResult:
    """Projected Adam over the free control points from each start; the best iterate wins.

    Args:
        cfg: the settings.
        checkpoint: file to write the optimiser state to every ``cfg.checkpoint_every`` iterations
            (torch tensors and plain values, read back with ``weights_only=True``).
        resume: continue from ``checkpoint`` when it exists; a checkpoint made for another problem
            (scenario, overrides, mode, order, objective, weights, layouts, starts, budgets) is
            refused with the differing fields named.
        progress: show a tqdm bar with the objective and 1 - Q_0(t_f).
        log: where to send one-line messages (default: nothing).
    """
    from tqdm.auto import tqdm

    say = log or (lambda s: None)
    t_start = time.perf_counter()
    obj = build_objective(cfg)
    proj = obj.projection
    problem = {**cfg.problem(), "scenario_resolved": obj.scenario.to_dict()}

    state: dict[str, Any] = dict(start_idx=0, adam=None, best=None, starts=[], history=[], elapsed=0.0,
                                 start_label="", start_info=None)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if resume and ckpt is not None and ckpt.exists():
        state = load_checkpoint(ckpt, problem)
        say(f"resumed from {ckpt}: start {state['start_idx']}, iteration {(state['adam'] or {}).get('it', 0)}")
    elapsed0 = float(state.get("elapsed", 0.0))

    def save_ckpt() -> None:
        if ckpt is not None:
            state["elapsed"] = elapsed0 + time.perf_counter() - t_start
            save_checkpoint(ckpt, {**state, "problem": problem})

    def out_of_time() -> bool:
        return cfg.time_limit is not None and elapsed0 + time.perf_counter() - t_start > cfg.time_limit

    while state["start_idx"] < len(cfg.starts):
        start = cfg.starts[state["start_idx"]]
        total = cfg.iters if start != "stationary" else cfg.stationary_iters
        if state["adam"] is None:  # fresh start
            if start == "stationary":
                x0, label = proj(obj.stationary_free()), "stationary"
            else:
                x0, labels = best_guess(obj, say)
                label = labels[0]
            j0, _, info0 = obj.evaluate(x0)
            state["adam"] = asdict(AdamState.start(x0, j0, info0))
            state.update(start_label=label, start_info=info0[0])
            say(f"start {start} ({label}): J = {j0[0]:.6g}, 1 - Q0 = {info0[0]['one_minus_q0']:.4g}")
        st = AdamState(**state["adam"])
        bar = tqdm(total=total, initial=st.it, desc=f"optimise [{start}]", disable=not progress, leave=True)

        def record(s: AdamState, loss: float, info: dict[str, float], start: str = start, bar: Any = bar) -> None:
            state["history"].append(dict(start=start, it=s.it - 1, **info,
                                         time=elapsed0 + time.perf_counter() - t_start))
            bar.set_postfix(J=f"{loss:.5g}", one_minus_q0=f"{info['one_minus_q0']:.4g}")
            bar.update(1)
            if s.it % cfg.checkpoint_every == 0:
                state["adam"] = asdict(s)
                save_ckpt()

        try:
            st = adam_iterations(obj, st, total, cfg.lr, cfg.lr_final, stop=out_of_time, on_iteration=record)
        except FloatingPointError as exc:
            say(f"{exc}: stopping this start")
        bar.close()
        sb = dict(x=st.best_x, loss=float(st.best_loss[0]), info=st.best_info[0], it=int(st.best_it[0]))
        state["starts"].append(dict(start=start, guess=state["start_label"], iterations=st.it,
                                    initial=state["start_info"], best=sb["info"], best_iteration=sb["it"]))
        if state["best"] is None or sb["loss"] < state["best"]["loss"]:
            state["best"] = dict(sb, start=start)
        say(f"start {start}: best J = {sb['loss']:.6g}, 1 - Q0 = {sb['info']['one_minus_q0']:.4g} "
            f"(iteration {sb['it']})")
        state.update(start_idx=state["start_idx"] + 1, adam=None)
        save_ckpt()
        if out_of_time():
            say("time limit reached")
            break

    best = state["best"]
    if best is None:
        raise RuntimeError("the time limit ran out before the first start was evaluated: raise --time-limit")
    assert proj.violation(best["x"]) <= 1e-9, "best iterate violates the acceleration bound"
    traj = obj.trajectory(best["x"], objective_value=best["loss"], one_minus_q0=best["info"]["one_minus_q0"],
                          start=best["start"], config=asdict(cfg))
    return OptimizeResult(traj, best["x"], best["info"], state["starts"], state["history"], obj,
                          elapsed0 + time.perf_counter() - t_start)

