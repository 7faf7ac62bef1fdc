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
from swarm_env.sim.tasks import Task, TaskDraw

from ..bernstein import BernsteinTrajectory
from .guesses import best_guess
from .loop import AdamState, adam_iterations
from .objective import DTYPES, OBJECTIVES, TrajectoryObjective, check_dtype
from .p0 import P0Objective, P0Validator

__all__ = ["START_KINDS", "OptimizeConfig", "OptimizeResult", "TimeLimitReached", "build_objective", "draw_objective",
           "init_free", "load_checkpoint", "optimize_layouts", "optimize_trajectories", "save_checkpoint", "task_draw"]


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
    """Settings of :func:`optimize_trajectories` (all written to the run folder).

    ``mode``: P1, P2 or P3 (the deterministic models, autograd through the simulator), or P0
    (the plan optimised for E_P0[HVU survival] directly, :class:`~agents.optimizer.p0.P0Objective`,
    ``p0_runs`` realisations per layout; usually started from a P2 plan, ``starts=("init",)``
    with ``init`` its trajectory file).
    ``p0_select_every`` k > 0: every k-th iterate (and each start's last and model-best iterate)
    is flown in P0 on ``p0_select_runs`` validation draws per layout (the seed
    :data:`~agents.optimizer.p0.P0_VALIDATION_SEED`, the same draws for every iterate) and the
    run returns the iterate of the highest P0 survival; 0 (the default here, so that library
    callers such as the comparisons and sweeps keep their plans; ``swarm optimize`` defaults to 5):
    the model's best iterate is returned.
    ``p0_screen_runs`` n > 0 (default 50, below ``p0_select_runs``): the selection in two stages
    at a fraction of the cost. Every validated iterate is first flown on the first n validation
    draws per layout (the screen); at the end of the run the ``p0_finalists`` best screened
    iterates are flown on all ``p0_select_runs`` draws and the best of those is returned (the
    model's best among them only if the screen ranks it there). Common random numbers make the
    screen rank iterates far more finely than its standard error says (the iterates share their
    draws); the finalists' scores are on the same draws as the one-stage selection's. 0 (or n >= ``p0_select_runs``): one stage, every
    validated iterate on all ``p0_select_runs`` draws.
    """

    scenario: str = "paper_100v25"
    mode: str = "P2"
    order: int = 15
    layout_seed: int = 0
    iters: int = 100  # Adam iterations from the heuristic (or init) start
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
    time_limit: float | None = None  # a safety stop (seconds): the run checkpoints and fails loudly
    overrides: dict[str, Any] = field(default_factory=dict)  # scenario field overrides
    p0_select_every: int = 0  # k > 0: validate every k-th iterate in P0, return the best (swarm optimize: 5)
    p0_select_runs: int = 200  # validation draws per layout (the finalists' when screening)
    p0_screen_runs: int = 50  # the screen's draws per layout (0: no screen, every iterate on p0_select_runs)
    p0_finalists: int = 3  # screened iterates re-flown on p0_select_runs draws
    p0_runs: int = 32  # mode P0: realisations per layout of the objective's sample
    p0_resample_every: int = 0  # mode P0: new draws every this many iterations (0: one fixed sample)
    init: str | None = None  # a trajectory file (swarm optimize's trajectory.npz): the "init" start
    # a task draw instead of ``scenario`` / ``layout_seed``: {"suite": name, "data": the task's mapping}
    # (a :class:`~swarm_env.sim.tasks.Task`), planned for its held-out draw number ``draw``
    task: dict[str, Any] | None = None
    draw: int = 0

    def __post_init__(self) -> None:
        self.starts = tuple(self.starts)
        ints = ("order", "layout_seed", "iters", "stationary_iters", "layouts", "checkpoint_every", "p0_select_every",
                "p0_select_runs", "p0_screen_runs", "p0_finalists", "p0_runs", "p0_resample_every", "draw")
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        for name, lo in (("iters", 0), ("stationary_iters", 0), ("layout_seed", 0), ("layouts", 1),
                         ("checkpoint_every", 1), ("order", 3), ("p0_select_every", 0), ("p0_select_runs", 2),
                         ("p0_screen_runs", 0), ("p0_finalists", 1), ("p0_runs", 2), ("p0_resample_every", 0),
                         ("draw", 0)):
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
            raise ValueError("starts: give at least one of 'heuristic', 'stationary', 'init'")
        bad = [s for s in self.starts if s not in START_KINDS]
        if bad:
            raise ValueError(f"starts: unknown start(s) {bad}: use 'heuristic', 'stationary' and/or 'init'")
        if ("init" in self.starts) != (self.init is not None):
            raise ValueError("init: the 'init' start needs init=<trajectory file>, and init needs 'init' in starts")
        check_dtype(self.dtype)
        if self.p0_screen_runs == 1:
            raise ValueError("p0_screen_runs must be 0 (no screen) or >= 2 validation draws, got 1")
        if self.mode not in ("P0", "P1", "P2", "P3"):
            raise ValueError(f"mode must be P1, P2, P3 (autograd) or P0 (the Monte Carlo objective), got {self.mode!r}")
        if self.task is not None:
            if not (isinstance(self.task, dict) and isinstance(self.task.get("suite"), str)
                    and isinstance(self.task.get("data"), dict)):
                raise ValueError("task: expected {'suite': <suite name>, 'data': <the task's mapping>}, got "
                                 f"{self.task!r}")
            if self.layouts != 1 or self.overrides:
                raise ValueError("task: a task draw is one engagement of the task's own scenario: use layouts=1 and "
                                 "no scenario overrides (change the task in its suite instead)")

    def problem(self) -> dict[str, Any]:
        """The fields that define the problem and its iterates (what a checkpoint must match)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()
                if k not in ("checkpoint_every", "time_limit")}

    @property
    def p0_screening(self) -> bool:
        """Whether the P0 selection screens (two stages, :class:`OptimizeConfig`'s docstring)."""
        return self.p0_select_every > 0 and 0 < self.p0_screen_runs < self.p0_select_runs


START_KINDS = ("heuristic", "stationary", "init")


class TimeLimitReached(RuntimeError):
    """The safety time limit stopped a run before its iteration budget (the run is checkpointed)."""


@dataclass
class OptimizeResult:
    trajectory: BernsteinTrajectory
    x: np.ndarray
    info: dict[str, float]
    starts: list[dict[str, Any]]
    history: list[dict[str, Any]]
    objective: TrajectoryObjective
    wall_s: float
    selection: dict[str, Any] | None = None  # the P0 validation: rows, chosen, model_best (x, info)


def task_draw(cfg: OptimizeConfig) -> TaskDraw:
    """The task draw ``cfg`` plans for (``cfg.task`` set): the task's held-out draw ``cfg.draw``,
    the draw :func:`train.benchmark.run_benchmark` evaluates as that task's draw ``cfg.draw``."""
    if cfg.task is None:
        raise ValueError("task_draw: this configuration names no task")
    return Task(cfg.task["data"], suite=cfg.task["suite"]).heldout_draws(1, cfg.draw)[0]


def draw_objective(draw: TaskDraw, mode: str, order: int, dtype: str = "float32", w_attackers: float | None = None,
                   w_defenders: float = 0.0, objective: str = "log_hazard") -> TrajectoryObjective:
    """The shared-plan objective of one task draw: its scenario from its initial state (the draw's
    own layout, :meth:`TaskDraw.layout`, as the benchmark flies it)."""
    from swarm_env import Simulator

    sc = draw.scenario.replace(mode=mode)
    att, dfd = draw.layout(torch.float64)
    state = Simulator(sc, batch_size=1, seed=0, dtype=torch.float64).reset(attacker_pos=att, defender_pos=dfd)
    obj = TrajectoryObjective.from_state(sc, state, mode, order, dtype=DTYPES[check_dtype(dtype)],
                                         w_attackers=w_attackers, w_defenders=w_defenders, objective=objective,
                                         shared=True)
    obj.layout_seed = draw.layout_seed  # a label (the positions are the draw's, not this seed's layout)
    obj.draw = draw
    return obj


def build_objective(cfg: OptimizeConfig) -> TrajectoryObjective | P0Objective:
    """The objective ``cfg`` describes (robust over ``cfg.layouts`` attacker layouts when K > 1; a
    task draw's when ``cfg.task``); in mode P0 the :class:`P0Objective` on the geometry of the P2 objective."""
    mode = "P2" if cfg.mode == "P0" else cfg.mode
    if cfg.task is not None:
        base = draw_objective(task_draw(cfg), mode, cfg.order, cfg.dtype, cfg.w_attackers, cfg.w_defenders,
                              cfg.objective)
        # what its plans are for (in every trajectory file): fly them with --task SUITE:TASK --draw K
        base.plan_meta = dict(task=f"{cfg.task['suite']}:{cfg.task['data']['name']}", draw=cfg.draw,
                              draw_label=base.draw.label)
    else:
        sc = load_scenario(cfg.scenario, **cfg.overrides)
        layouts = None
        if cfg.layouts > 1:  # the nominal layout and K - 1 sampled ones (never the held-out seeds)
            layouts = [cfg.layout_seed, *training_layout_seeds(cfg.layouts - 1, offset=cfg.layout_seed)]
        base = TrajectoryObjective(sc, mode, cfg.layout_seed, cfg.order, cfg.dtype, cfg.w_attackers, cfg.w_defenders,
                                   cfg.objective, attacker_layouts=layouts, shared=True)
    if cfg.mode == "P0":
        return P0Objective(base, cfg.p0_runs, resample_every=cfg.p0_resample_every)
    return base


def _geometry(obj: TrajectoryObjective | P0Objective) -> TrajectoryObjective:
    return obj.base if isinstance(obj, P0Objective) else obj


def init_free(obj: TrajectoryObjective | P0Objective, path: str | Path) -> np.ndarray:
    """The free control points of the plan in ``path`` (a trajectory file), checked against ``obj``."""
    traj = BernsteinTrajectory.load(path)
    c = traj.control_points.double().numpy()
    want = (obj.scenario.n_defenders, obj.order + 1, 3)
    if c.shape != want:
        raise ValueError(f"init: {path} has control points {c.shape}, this problem needs {want} "
                         f"(order {obj.order}, {obj.scenario.n_defenders} defenders): use --order {c.shape[1] - 1}")
    if not np.allclose(c[:, :2], obj.fixed, atol=1e-6):
        raise ValueError(f"init: {path} starts elsewhere than this problem's defenders (layout seed "
                         f"{obj.layout_seed}): optimise it with the layout seed (or --task/--draw) it was made for")
    return obj.projection(c[:, 2:].copy())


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

    "Best": the highest P0 survival on the validation draws when ``cfg.p0_select_every`` > 0
    (the iterates validated: every k-th, and each start's last and model-best; when
    ``cfg.p0_screening``, those are screened on ``cfg.p0_screen_runs`` draws and the finalists
    re-flown on ``cfg.p0_select_runs``), else the lowest objective. The result's ``selection``
    keeps every validated iterate's objective and P0 survival (``stage`` "screen" or "final";
    one-stage rows are "final"), and the model-best iterate.

    Args:
        cfg: the settings.
        checkpoint: file to write the optimiser state to every ``cfg.checkpoint_every`` iterations,
            at the end of every start, and on an interrupt (torch tensors and plain values, read
            back with ``weights_only=True``).
        resume: continue from ``checkpoint``; a missing checkpoint is an error (nothing to resume),
            one made for another problem (scenario, overrides, mode, order, objective, weights,
            layouts, starts, budgets, P0 settings) is refused with the differing fields named.
        progress: show a tqdm bar with the objective and 1 - Q_0(t_f).
        log: where to send one-line messages (default: nothing).

    Interrupts: SIGINT (Ctrl-C) stops at the next iteration boundary, writes the checkpoint and
    raises KeyboardInterrupt (a second Ctrl-C interrupts at once, and still writes the state of the
    last completed iteration). ``cfg.time_limit`` is a safety stop: the run is checkpointed and
    :class:`TimeLimitReached` is raised (results that depend on the machine's speed are not written).
    """
    import signal
    import threading

    from tqdm.auto import tqdm

    say = log or (lambda s: None)
    t_start = time.perf_counter()
    obj = build_objective(cfg)
    proj = obj.projection
    problem = {**cfg.problem(), "scenario_resolved": obj.scenario.to_dict()}

    state: dict[str, Any] = dict(start_idx=0, adam=None, best=None, starts=[], history=[], elapsed=0.0,
                                 start_label="", start_info=None, p0_rows=[], p0_best=None, p0_cands=[])
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if resume:
        if ckpt is None or not ckpt.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt} (nothing to resume): run without --resume to "
                                    "start afresh")
        state = {**state, **load_checkpoint(ckpt, problem)}
        say(f"resumed from {ckpt}: start {state['start_idx']}, iteration {(state['adam'] or {}).get('it', 0)}")
    elapsed0 = float(state.get("elapsed", 0.0))
    validator = P0Validator(_geometry(obj), cfg.p0_select_runs) if cfg.p0_select_every > 0 else None
    screen = P0Validator(_geometry(obj), cfg.p0_screen_runs) if cfg.p0_screening else None

    def save_ckpt() -> None:
        if ckpt is not None:
            state["elapsed"] = elapsed0 + time.perf_counter() - t_start
            save_checkpoint(ckpt, {**state, "problem": problem})

    def out_of_time() -> bool:
        return cfg.time_limit is not None and elapsed0 + time.perf_counter() - t_start > cfg.time_limit

    interrupted = {"flag": False}

    def stop() -> bool:
        return interrupted["flag"] or out_of_time()

    def on_sigint(signum: int, frame: Any) -> None:
        if interrupted["flag"]:
            raise KeyboardInterrupt
        interrupted["flag"] = True
        say("interrupt: stopping at the next iteration boundary (Ctrl-C again to stop at once)")

    def rank(row: dict[str, Any]) -> tuple[float, float]:
        return (row["p0_survival_rb"], -row["objective"])  # a tie goes to the iterate the model ranks better

    def validate(start: str, it: int, x: np.ndarray, info: dict[str, float], final: bool = False) -> None:
        stage = "final" if (final or screen is None) else "screen"
        if validator is None or interrupted["flag"] or any(
                r["start"] == start and r["it"] == it and r.get("stage", "final") == stage for r in state["p0_rows"]):
            return
        v = (validator if stage == "final" else screen)(x)
        row = dict(start=start, it=int(it), stage=stage, objective=float(info["objective"]),
                   one_minus_q0=float(info["one_minus_q0"]), p0_survival=v["survival"], p0_lo=v["lo"], p0_hi=v["hi"],
                   p0_survival_rb=v["survival_rb"], p0_se_rb=v["se_rb"], p0_attackers_destroyed=v["attackers_destroyed"],
                   p0_defenders_lost=v["defenders_lost"], p0_runs=v["runs"])
        state["p0_rows"].append(row)
        if stage == "screen":  # a candidate for the finals
            state["p0_cands"].append(dict(x=np.array(x, dtype=np.float64), row=row, info=dict(info), start=start))
            return
        b = state["p0_best"]
        if b is None or rank(row) > rank(b["row"]):
            state["p0_best"] = dict(x=np.array(x, dtype=np.float64), row=row, info=dict(info), start=start)

    def finals() -> None:
        """The screen's ``p0_finalists`` best, flown on all the validation draws (the model's best is
        one of them only if the screen ranks it there: its screen row is its score otherwise)."""
        for c in sorted(state["p0_cands"], key=lambda c: rank(c["row"]), reverse=True)[:cfg.p0_finalists]:
            validate(c["start"], c["row"]["it"], c["x"], c["info"], final=True)

    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGINT, on_sigint)
    try:
        while state["start_idx"] < len(cfg.starts):
            start = cfg.starts[state["start_idx"]]
            total = cfg.stationary_iters if start == "stationary" else cfg.iters
            if state["adam"] is None:  # fresh start
                if start == "stationary":
                    x0, label = proj(obj.stationary_free()), "stationary"
                elif start == "init":
                    x0, label = init_free(obj, cfg.init), f"init {cfg.init}"
                else:
                    x0, labels = best_guess(_geometry(obj), say)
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
                state["adam"] = asdict(s)  # the last completed iteration: what an interrupt saves
                if s.it % cfg.checkpoint_every == 0:
                    save_ckpt()

            def inspect(it: int, x: np.ndarray, losses: np.ndarray, infos: list[dict], start: str = start,
                        total: int = total) -> None:
                if it % max(1, cfg.p0_select_every) == 0 or it >= total:
                    validate(start, it, x, infos[0])

            try:
                st = adam_iterations(obj, st, total, cfg.lr, cfg.lr_final, stop=stop, on_iteration=record,
                                     inspect=inspect)
            except FloatingPointError as exc:
                say(f"{exc}: stopping this start")
            bar.close()
            if interrupted["flag"]:
                state["adam"] = asdict(st)
                save_ckpt()
                raise KeyboardInterrupt(f"interrupted at iteration {st.it} of start {start!r}: checkpoint "
                                        f"{ckpt if ckpt is not None else '(none: no checkpoint file given)'}; "
                                        "--resume continues")
            if out_of_time():
                state["adam"] = asdict(st)
                save_ckpt()
                raise TimeLimitReached(
                    f"the safety time limit ({cfg.time_limit:g} s) stopped start {start!r} at iteration {st.it} of "
                    f"{total}: results are only written for the full iteration budget (they would depend on this "
                    f"machine's speed); --resume continues from {ckpt}, or raise the limit")
            sb = dict(x=st.best_x, loss=float(st.best_loss[0]), info=st.best_info[0], it=int(st.best_it[0]))
            validate(start, sb["it"], sb["x"], sb["info"])  # the model's choice is scored too
            state["starts"].append(dict(start=start, guess=state["start_label"], iterations=st.it,
                                        initial=state["start_info"], best=sb["info"], best_iteration=sb["it"]))
            if state["best"] is None or sb["loss"] < state["best"]["loss"]:
                state["best"] = dict(sb, start=start)
            say(f"start {start}: best J = {sb['loss']:.6g}, 1 - Q0 = {sb['info']['one_minus_q0']:.4g} "
                f"(iteration {sb['it']})")
            state.update(start_idx=state["start_idx"] + 1, adam=None)
            save_ckpt()
    except KeyboardInterrupt:
        if not interrupted["flag"]:  # interrupted inside an iteration: keep the last completed one
            save_ckpt()
        raise
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)

    best = state["best"]
    selection = None
    if screen is not None:  # an interrupt here keeps the finals flown so far (--resume flies the rest)
        try:
            finals()
        finally:
            save_ckpt()
    if validator is not None:
        pb = state["p0_best"]
        selection = dict(rows=state["p0_rows"], every=cfg.p0_select_every, runs=cfg.p0_select_runs,
                         screen_runs=cfg.p0_screen_runs if screen is not None else 0,
                         finalists=cfg.p0_finalists if screen is not None else 0,
                         seed=validator.seed, chosen=dict(pb["row"]),
                         model_best=dict(x=best["x"], start=best["start"], it=best["it"], info=best["info"]))
        say(f"P0 selection: iteration {pb['row']['it']} of start {pb['start']} (P0 survival "
            f"{pb['row']['p0_survival_rb']:.3f} on {validator.runs} validation draws per layout; the model's best, "
            f"iteration {best['it']}, "
            + next((f"{r['p0_survival_rb']:.3f} on {r['p0_runs']} draws" for r in sorted(
                state["p0_rows"], key=lambda r: r.get("stage", "final") != "final")
                if r["start"] == best["start"] and r["it"] == best["it"]), "n/a") + ")")
        best = dict(x=pb["x"], loss=pb["row"]["objective"], info=pb["info"], start=pb["start"], it=pb["row"]["it"])
    assert proj.violation(best["x"]) <= 1e-9, "best iterate violates the acceleration bound"
    meta = dict(objective_value=best["loss"], one_minus_q0=best["info"]["one_minus_q0"], start=best["start"],
                iteration=best["it"], config=asdict(cfg))
    if selection is not None:
        meta["p0_validation"] = {k: v for k, v in selection["chosen"].items()}
    traj = obj.trajectory(best["x"], **meta)
    return OptimizeResult(traj, best["x"], best["info"], state["starts"], state["history"], obj,
                          elapsed0 + time.perf_counter() - t_start, selection)
