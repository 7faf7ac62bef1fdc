"""A task's draws as a trainer and the benchmark meet them: each draw's own open-loop plan and a policy's
evaluation on draws.

* :func:`draw_plan_points` is *the* per-draw open-loop Bernstein plan (the leaderboard's open-loop row,
  the base of a policy with ``policy.residual: draw_plan``, the start of "MPC from the per-draw plan"):
  from the draw's initial state, the best heuristic guess then projected-Adam iterations of the one loop
  (:mod:`agents.optimizer`); :func:`draw_plan_tracker` and :func:`replan_from_points` make it a tracker or
  a receding-horizon controller.
* :class:`TaskDraws` (``dagger.task: SUITE:TASK``): the training pool of a task, its validation draws
  (training distribution, their own seed stream :data:`TASK_VALIDATION_OFFSET`: disjoint from every
  training pool and from the held-out draws), each draw's plan computed once, and the pooled evaluation of
  a policy on draws (Rao-Blackwellised HVU survival, intervals over the draws).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from agents.spec import DRAW_PLAN
from swarm_env.sim.tasks import Task, TaskDraw

from .config import ConfigError, read_config

if TYPE_CHECKING:  # torch and the policies load when a draw is evaluated, not when the CLI starts
    from agents.feedback import APGController
    from swarm_env import Scenario

__all__ = ["OPEN_LOOP_OPTIONS", "REPLAN_OPTIONS", "TASK_VALIDATION_OFFSET", "TaskDraws", "draw_plan_points",
           "draw_plan_tracker", "load_task", "replan_from_points", "tracker_from_points"]

OPEN_LOOP_OPTIONS = {"mode", "order", "iters", "lr", "lr_final", "objective", "w_attackers", "w_defenders"}
REPLAN_OPTIONS = {"replan_every", "iters", "lr", "lr_final", "window", "min_horizon", "omega", "max_batch"}
#: offset (:meth:`swarm_env.sim.tasks.Task.training_draws`) of a task's validation draws: training
#: distribution, disjoint from the training pools (offset = a config's seed) and from the held-out draws
TASK_VALIDATION_OFFSET = 99


def load_task(spec: str) -> Task:
    """``"SUITE:TASK"``: the task ``TASK`` of the suite ``configs/suites/SUITE.yaml`` (by name or path), drawn
    exactly as ``swarm benchmark`` draws it (the suite's name keys the draws)."""
    suite, colon, name = str(spec).rpartition(":")
    if not colon or not suite or not name:
        raise ConfigError(f"task {spec!r}: give SUITE:TASK, e.g. paper_calibrated:small_20v5")
    data, _ = read_config(suite, "suites", "suite")
    tasks = {t.get("name"): t for t in data.get("tasks") or [] if isinstance(t, dict)}
    if name not in tasks:
        raise ValueError(f"task {spec!r}: {name!r} is not a task of suite {data.get('name')!r} ({sorted(map(str, tasks))})")
    return Task(tasks[name], suite=str(data.get("name", "suite")))


def draw_plan_points(draw: TaskDraw, options: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The per-draw open-loop Bernstein plan's control points, (1, M, n + 1, 3) as numpy: from the
    draw's initial state (what an open-loop plan may use), the best heuristic guess then ``iters``
    projected-Adam iterations of the one loop (:mod:`agents.optimizer`) in a deterministic mode
    (``options``: mode, order, iters, lr, lr_final, objective, w_attackers, w_defenders). Deterministic:
    the same draw and options give the same plan. Returns ``(control points, build info)``."""
    import numpy as np
    import torch

    from agents.optimizer.guesses import best_guess
    from agents.optimizer.loop import AdamState, adam_iterations
    from agents.optimizer.objective import TrajectoryObjective
    from swarm_env import Simulator

    bad = sorted(set(options) - OPEN_LOOP_OPTIONS)
    if bad:
        raise ConfigError(f"the per-draw plan takes {sorted(OPEN_LOOP_OPTIONS)}, got {bad}")
    o = {"mode": "P2", "order": 7, "iters": 10, "lr": 0.3, "lr_final": 0.03, "objective": "log_hazard",
         "w_attackers": None, "w_defenders": 0.0, **options}
    t0 = time.perf_counter()
    sc = draw.scenario.replace(mode=o["mode"])
    att, dfd = draw.layout(torch.float32)
    sim = Simulator(sc, batch_size=1, seed=0, dtype=torch.float32)
    state = sim.reset(attacker_pos=att, defender_pos=dfd)
    obj = TrajectoryObjective.from_state(sc, state, o["mode"], int(o["order"]), dtype=torch.float32,
                                         w_attackers=o["w_attackers"], w_defenders=o["w_defenders"],
                                         objective=o["objective"], shared=False)
    x0, labels = best_guess(obj)
    j0, _, info0 = obj.evaluate(x0)
    st = adam_iterations(obj, AdamState.start(x0, j0, info0), int(o["iters"]), float(o["lr"]), float(o["lr_final"]))
    cp = np.asarray(obj.control_points(st.best_x))
    return cp, {"per_draw_build_s": time.perf_counter() - t0, "guess": labels, "iters": int(o["iters"]),
                "order": int(o["order"]), "plan_mode": o["mode"], "objective": o["objective"]}


def draw_plan_tracker(draw: TaskDraw, options: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The draw's plan (:func:`draw_plan_points`) as a :class:`agents.tracking.PlanTracker`: the base of
    a policy trained on a task's draws (``policy.residual: draw_plan``)."""
    cp, info = draw_plan_points(draw, options)
    return tracker_from_points(cp, draw), info


def tracker_from_points(cp: Any, draw: TaskDraw) -> Any:
    """A :class:`agents.tracking.PlanTracker` of the draw's plan ``cp`` ((1, M, n + 1, 3) control points)."""
    import torch

    from agents.bernstein import BernsteinTrajectory
    from agents.tracking import PlanTracker

    return PlanTracker(BernsteinTrajectory(torch.as_tensor(cp[0]), draw.scenario.t_final))


def replan_from_points(cp: Any, draw: TaskDraw, info: dict[str, Any], replan: dict[str, Any]) -> Any:
    """Receding-horizon re-planning (:class:`agents.mpc.RecedingHorizonController`, keywords ``replan``)
    from the draw's plan ``cp`` in the plan's mode and objective (``info`` of :func:`draw_plan_points`)."""
    import torch

    from agents.bernstein import BernsteinTrajectory
    from agents.mpc import RecedingHorizonController

    bad = sorted(set(replan) - REPLAN_OPTIONS)
    if bad:
        raise ConfigError(f"re-planning from the draw's plan takes {sorted(REPLAN_OPTIONS)}, got {bad}")
    plan = BernsteinTrajectory(torch.as_tensor(cp[0]), draw.scenario.t_final)
    return RecedingHorizonController(plan=plan, mode=info["plan_mode"], objective=info["objective"], **replan)


class TaskDraws:
    """The draws a task-trained policy meets (``dagger.task``): the training pool, the validation draws,
    each draw's plan (computed once, deterministic) and the controllers built from it."""

    def __init__(self, spec: str, cfg: Any) -> None:
        from swarm_env.sim.tasks import training_only

        self.task = load_task(spec)
        self.spec = spec
        base = self.task.data.get("scenario", "small_20v5")
        if base != cfg.scenario:
            raise ValueError(f"dagger.task {spec!r} draws from scenario {base!r} but the config's scenario is "
                             f"{cfg.scenario!r}: set scenario: {base}")
        d = cfg.dagger
        if cfg.seed == TASK_VALIDATION_OFFSET:
            raise ValueError(f"seed {cfg.seed}: the training pool would be the validation draws (offset "
                             f"{TASK_VALIDATION_OFFSET}); use another seed")
        self.pool = training_only(self.task.training_draws(d.layout_pool, offset=cfg.seed), "dagger.task")
        self.draw_plan = cfg.policy.draw_plan
        self._plans: dict[str, tuple[object, dict]] = {}

    def validation(self, n: int):
        from swarm_env.sim.tasks import training_only

        return training_only(self.task.training_draws(n, offset=TASK_VALIDATION_OFFSET), "validation")

    def round_draws(self, round_: int, size: int):
        return [self.pool[(round_ * size + j) % len(self.pool)] for j in range(size)]

    def plan(self, draw: TaskDraw) -> tuple[Any, dict]:
        """The draw's plan (:func:`draw_plan_points` with ``policy.draw_plan``), computed once."""
        if draw.label not in self._plans:
            self._plans[draw.label] = draw_plan_points(draw, self.draw_plan)
        return self._plans[draw.label]

    def tracker(self, draw: TaskDraw) -> Any:
        return tracker_from_points(self.plan(draw)[0], draw)

    def teacher(self, spec: str, draw, scenario: Scenario):
        """The teacher of ``draw``: ``mpc:draw_plan?OPTS`` re-plans from the draw's plan, any other spec is
        resolved on the draw's scenario."""
        from agents import resolve_controller
        from agents.registry import split_options

        head, opts = split_options(spec)
        if head == "mpc:draw_plan":
            if self.draw_plan is None:
                raise ValueError("dagger.teacher 'mpc:draw_plan' re-plans from the draw's plan: set policy.draw_plan "
                                 "(and policy.residual: draw_plan)")
            cp, info = self.plan(draw)
            return replan_from_points(cp, draw, info, opts)
        return resolve_controller(spec, scenario)

    def prepare(self, ctrl: APGController, draw) -> None:
        """Give a residual on the draw's plan its base (nothing for another policy)."""
        if ctrl.residual == DRAW_PLAN:
            ctrl.set_base(self.tracker(draw))

    def evaluate(self, ctrl: APGController, draws, runs: int, seed: int, mode: str = "P0") -> dict[str, Any]:
        """``ctrl`` on ``draws`` x ``runs`` realisations (``seed``; every draw the same seed): the pooled
        summary (RB HVU survival as ``hvu_survival``, intervals over the draws) and ``by_draw``."""
        import numpy as np
        import torch

        from swarm_env.sim.stats import cluster_interval, estimator_summary

        from .evaluation import evaluate_controller

        cols: dict[str, list] = {"hvu_alive": [], "hvu_rb": [], "attackers_destroyed": [], "defenders_lost": []}
        by_draw, clusters, wall = [], [], 0.0
        for i, d in enumerate(draws):
            self.prepare(ctrl, d)
            att, dfd = d.layout(torch.float32)
            res = evaluate_controller(ctrl, d.scenario, mode=mode, runs=runs, seed=seed, layout_seed=None,
                                      attacker_pos=att, defender_pos=dfd)
            for k in cols:
                cols[k].append(np.asarray(res["per_run"][k], dtype=float))
            clusters.append(np.full(len(cols["hvu_rb"][-1]), i))
            by_draw.append(float(cols["hvu_rb"][-1].mean()))
            wall += float(res["wall_s"])
        x = {k: np.concatenate(v) for k, v in cols.items()}
        cl = np.concatenate(clusters)
        est = estimator_summary(x["hvu_alive"], x["hvu_rb"], cl)
        rb, be = est["rao_blackwell_layouts"], est["bernoulli_layouts"]
        return {"mode": mode, "runs": int(x["hvu_rb"].size), "draws": [d.label for d in draws], "task": self.spec,
                "hvu_survival": {k: float(rb[k]) for k in ("mean", "lo", "hi")},
                "hvu_survival_bernoulli": {k: float(be[k]) for k in ("mean", "lo", "hi")},
                "attackers_destroyed": {k: float(v) for k, v in cluster_interval(x["attackers_destroyed"], cl).items()},
                "defenders_lost": {k: float(v) for k, v in cluster_interval(x["defenders_lost"], cl).items()},
                "by_draw": by_draw, "wall_s": wall,
                "note": "task draws (validation, training distribution); hvu_survival is the Rao-Blackwellised estimate"}


