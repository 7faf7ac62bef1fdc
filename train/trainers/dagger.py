"""Distilling a model-based teacher into a feedback policy by DAgger: ``swarm train`` with
``algo: dagger`` (config section ``dagger:``).

The student is the same network and controller as ``algo: apg``'s (:class:`agents.feedback.FeedbackPolicy`
driven by :class:`agents.feedback.APGController`, usually a residual on the plan tracker with the plan
features): it acts from the defenders' own observations in a fraction of a millisecond, on any
layout. The teacher is any controller spec, typically receding-horizon re-planning (``mpc:PLAN``,
:mod:`agents.mpc`), which beats the open-loop plan under P0 but costs a batched optimisation
every few seconds of every engagement. DAgger (Ross, Gordon & Bagnell, AISTATS 2011) makes the
student's own mistakes part of its training set:

1. round r rolls ``dagger.runs`` engagements out in ``dagger.mode`` (P0 by default: the random
   losses feedback must answer) on ``dagger.layouts`` attacker layouts against the defenders of
   ``env.layout_seed`` (the nominal attackers first, then the next layouts of a pool of
   ``dagger.layout_pool`` training layouts, :func:`swarm_env.sim.rng.training_layout_seeds`; never the
   held-out ones), with P0 draws from a seed of the round (:func:`collection_seed`, never an
   evaluation seed);
2. in the first ``dagger.teacher_rounds`` rounds the teacher acts (behaviour cloning); afterwards
   the student acts and the teacher runs beside it on the very states the student reaches (its
   re-plans start from them), so the labels cover the student's distribution of states;
3. every decision of a living defender in an engagement that is still undecided is a sample:
   the student's observation and the label, the teacher's action relative to the student's base
   averaged over the decision, ``mean_k (u_teacher,k - u_base,k) / u_max`` (the correction that,
   held over the decision as the student holds it, matches the teacher's mean acceleration);
4. the student is fitted to all samples so far (mean squared error of its tanh output, ``epochs``
   passes, Adam at ``lr``, minibatches in a seeded order).

**On a task** (``dagger.task: SUITE:TASK``, a task of ``configs/suites/SUITE.yaml``,
:mod:`swarm_env.sim.tasks`) the engagements of a round are ``dagger.layouts`` of the task's
*training* draws (a pool of ``dagger.layout_pool``, cycled; each draw its own scenario, swarm and
defence; held-out draws are refused), ``runs / layouts`` P0 engagements each. With
``policy.residual: draw_plan`` the student's base is each draw's own open-loop plan
(``policy.draw_plan``: the recipe of :func:`train.benchmark.draw_plan_points`, the per-draw plan of
the leaderboard), and the teacher ``mpc:draw_plan?...`` re-plans from that same plan (the
leaderboard's "MPC from the per-draw plan"); the student then needs no optimisation online beyond
the plan made at t = 0. The periodic evaluation and ``select:`` run on validation draws of the
task (training distribution, a seed stream of their own: :data:`train.task_draws.TASK_VALIDATION_OFFSET`), with
the Rao-Blackwellised HVU survival pooled over the draws.

A round is the unit of ``eval.freq`` / ``checkpoint.freq``. Checkpoints (``ckpt_*_state.pt``) hold
the policy and the aggregated samples as tensors (read with ``weights_only=True``), so ``--resume``
after a kill continues with the same data and a resumed run equals an uninterrupted one. The run
folder is :mod:`train.trainers.apg`'s (same files, same loop: :func:`train.trainers.apg.train_feedback`) and is a
controller spec. TensorBoard: ``dagger/samples``, ``dagger/fit_mse``, ``dagger/label_var``,
``dagger/acting_survival`` (P0 survival of whoever acted), ``dagger/teacher_s``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from agents.feedback import APGController
from swarm_env import Scenario, SimState, Simulator, layout_set, load_scenario
from swarm_env.sim.rng import training_layout_seeds

from ..config import TrainConfig
from ..task_draws import TASK_VALIDATION_OFFSET, TaskDraws
from .feedback_loop import FeedbackTrainer, layout_cycle, train_feedback

__all__ = ["TASK_VALIDATION_OFFSET", "DaggerRecorder", "TaskDraws", "collection_seed", "train_dagger"]  # re-exported

STATE_FORMAT = "swarm-engage dagger training state v1"
_COLLECTION_SEED_BASE = 3_000_000


def collection_seed(seed: int, round_: int) -> int:
    """The simulator seed of round ``round_``'s engagements (P0 draws): far from the evaluation seeds
    (``eval.seed``, 12345 by default, and the 0, 1, ... of ``swarm evaluate`` / ``compare``)."""
    return _COLLECTION_SEED_BASE + 1_000 * int(seed) + int(round_)


class DaggerRecorder:
    """A controller that lets the teacher or the student act and records the student's samples.

    Both run at every physics step (the teacher must see every state to keep its own plan current);
    at each decision the student's observation is kept with the mask of the defenders whose sample
    counts, and the label accumulates over the decision's steps.
    """

    open_loop = False

    def __init__(self, teacher: Any, student: APGController, teacher_acts: bool) -> None:
        self.teacher, self.student, self.teacher_acts = teacher, student, teacher_acts
        self.obs: list[torch.Tensor] = []
        self.labels: list[torch.Tensor] = []
        self.masks: list[torch.Tensor] = []

    def reset(self, sim: Simulator) -> None:
        if hasattr(self.teacher, "reset"):
            self.teacher.reset(sim)
        self.student.reset(sim)
        self._every, self._u_max = self.student._every, self.student._u_max
        self.obs, self.labels, self.masks = [], [], []
        self._acc: torch.Tensor | None = None
        self._n = 0

    def __call__(self, state: SimState) -> torch.Tensor:
        k = int(state.step.max())
        u_t = self.teacher(state)
        u_s = self.student(state)
        u_b = self.student.last_base.to(u_t.dtype) if self.student.base is not None else torch.zeros_like(u_t)
        if k % self._every == 0:
            self._close()
            self.obs.append(self.student.observe(state).detach().float())
            undecided = (state.hvu_q > 0) & state.attacker_alive.any(-1)
            self.masks.append(state.defender_alive & undecided[:, None])
            self._acc, self._n = torch.zeros_like(u_t), 0
        self._acc = self._acc + (u_t - u_b) / self._u_max
        self._n += 1
        return u_t if self.teacher_acts else u_s.to(u_t.dtype)

    def _close(self) -> None:
        if self._acc is not None and self._n:
            self.labels.append((self._acc / self._n).detach().float())
            self._acc, self._n = None, 0

    def samples(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(S, obs_dim) observations and (S, 3) labels of the recorded decisions (masked)."""
        self._close()
        obs, lab, m = torch.stack(self.obs), torch.stack(self.labels), torch.stack(self.masks)
        return obs[m], lab[m]


class _Dagger(FeedbackTrainer):
    algo, state_format = "dagger", STATE_FORMAT

    def __init__(self, cfg: TrainConfig, scenario: Scenario) -> None:
        from agents import resolve_controller

        d = self.d = cfg.dagger
        self.cfg = cfg
        self.scenario = scenario.replace(mode=d.mode)
        self.ctrl = APGController.from_config(cfg, name="dagger")
        self._resolve = lambda: resolve_controller(d.teacher, self.scenario)
        self.draws = TaskDraws(d.task, cfg) if d.task is not None else None
        if self.draws is None:
            self._resolve()  # a bad spec fails here, before any round
        elif not d.teacher.startswith("mpc:draw_plan"):
            self.draws.teacher(d.teacher, self.draws.pool[0], self.draws.pool[0].scenario)
        self.layout_seed = cfg.env.layout_seed if cfg.env.layout_seed is not None else 0
        self.pool = training_layout_seeds(d.layout_pool, offset=cfg.seed)
        self.defenders = layout_set(self.scenario, self.layout_seed, [self.layout_seed])[1]
        self.x = torch.zeros(0, self.ctrl.policy.obs_dim)
        self.y = torch.zeros(0, 3)

    def seeds(self, round_: int) -> list[int]:
        return layout_cycle(self.layout_seed, self.pool, self.d.layouts, self.d.include_nominal, round_)

    def _attackers(self, round_: int) -> torch.Tensor:
        return layout_set(self.scenario, self.layout_seed, self.seeds(round_), self.d.runs // self.d.layouts)[0]

    def state(self) -> dict[str, Any]:
        return {"x": self.x, "y": self.y}

    def load(self, data: dict[str, Any]) -> None:
        x, y = data["x"], data["y"]
        if not (isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor) and x.shape[:1] == y.shape[:1]
                and x.shape[1:] == self.x.shape[1:] and y.shape[1:] == (3,)):
            raise ValueError("the checkpoint's samples do not match the policy's observation size")
        self.x, self.y = x, y

    def evaluate(self) -> dict[str, Any] | None:
        """Task mode: the periodic evaluation on ``dagger.eval_draws`` validation draws (else None: the
        shared loop's evaluation on the config's scenario)."""
        if self.draws is None:
            return None
        e = self.cfg.eval
        return self.draws.evaluate(self.ctrl, self.draws.validation(self.d.eval_draws),
                                   max(1, e.episodes // self.d.eval_draws), e.seed, e.mode)

    def validation_units(self, ctrl: APGController) -> Any:
        """Task mode: per-draw validation survivals of ``ctrl`` for ``select:`` (else None)."""
        import numpy as np

        if self.draws is None:
            return None
        sel = self.cfg.select
        res = self.draws.evaluate(ctrl, self.draws.validation(sel.layouts), sel.runs, sel.seed)
        return np.asarray(res["by_draw"]), {"draws": res["draws"], "hvu_survival": res["hvu_survival"],
                                            "wall_s": res["wall_s"]}

    def _collect_task(self, round_: int) -> tuple[torch.Tensor, torch.Tensor, float, float]:
        d, draws = self.d, self.draws
        per = d.runs // d.layouts
        xs, ys, alive, teacher_s = [], [], [], 0.0
        self.ctrl.policy.eval()
        for j, draw in enumerate(draws.round_draws(round_, d.layouts)):
            sc = draw.scenario.replace(mode=d.mode)
            teacher = draws.teacher(d.teacher, draw, sc)
            draws.prepare(self.ctrl, draw)
            rec = DaggerRecorder(teacher, self.ctrl, teacher_acts=round_ < d.teacher_rounds)
            sim = Simulator(sc, batch_size=per, seed=1_000 * collection_seed(self.cfg.seed, round_) + j)
            att, dfd = draw.layout(torch.float32)
            sim.reset(attacker_pos=att.expand(per, *att.shape), defender_pos=dfd.expand(per, *dfd.shape))
            rec.reset(sim)
            t0 = time.perf_counter()
            with torch.no_grad():
                sim.rollout(rec)
            wall = time.perf_counter() - t0
            teacher_s += float(teacher.cost_summary()["replan_wall_s"]) if hasattr(teacher, "cost_summary") else wall
            x, y = rec.samples()
            xs.append(x)
            ys.append(y)
            alive.append(sim.state.hvu_alive.double().mean())
        return torch.cat(xs), torch.cat(ys), float(torch.stack(alive).mean()), teacher_s

    def collect(self, round_: int) -> tuple[torch.Tensor, torch.Tensor, float, float]:
        """Round ``round_``'s samples, the acting controller's P0 survival and the teacher's seconds."""
        if self.draws is not None:
            return self._collect_task(round_)
        teacher = self._resolve()
        rec = DaggerRecorder(teacher, self.ctrl, teacher_acts=round_ < self.d.teacher_rounds)
        sim = Simulator(self.scenario, batch_size=self.d.runs, seed=collection_seed(self.cfg.seed, round_))
        sim.reset(attacker_pos=self._attackers(round_), defender_pos=self.defenders)
        rec.reset(sim)
        self.ctrl.policy.eval()
        t0 = time.perf_counter()
        with torch.no_grad():
            sim.rollout(rec)
        wall = time.perf_counter() - t0
        teacher_s = float(teacher.cost_summary()["replan_wall_s"]) if hasattr(teacher, "cost_summary") else wall
        x, y = rec.samples()
        return x, y, float(sim.state.hvu_alive.double().mean()), teacher_s

    def fit(self, round_: int) -> float:
        """``epochs`` passes over every sample so far; the last pass's mean squared error."""
        d, pol = self.d, self.ctrl.policy
        pol.train()
        opt = torch.optim.Adam(pol.parameters(), lr=d.lr)
        y = self.y.clamp(-0.995, 0.995)  # inside tanh's range
        gen = torch.Generator().manual_seed(1_000_003 * self.cfg.seed + round_)
        n, mse = len(self.x), float("nan")
        for _ in range(d.epochs):
            total = 0.0
            for idx in torch.randperm(n, generator=gen).split(d.batch_size):
                loss = (pol(self.x[idx]) - y[idx]).square().mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            mse = total / max(n, 1)
        pol.eval()
        return mse

    def step(self, it: int) -> tuple[dict[str, float], dict[str, str], float]:
        x, y, acting, teacher_s = self.collect(it)
        self.x, self.y = torch.cat([self.x, x]), torch.cat([self.y, y])
        mse = self.fit(it)
        scalars = {"dagger/samples": float(len(self.x)), "dagger/new_samples": float(len(x)),
                   "dagger/fit_mse": mse, "dagger/label_var": float(self.y.var(0).mean()),
                   "dagger/acting_survival": acting, "dagger/teacher_s": teacher_s}
        postfix = {"samples": str(len(self.x)), "mse": f"{mse:.3g}", "acting": f"{acting:.2f}"}
        return scalars, postfix, self.d.runs * self.scenario.t_final


def train_dagger(cfg: TrainConfig, run: Path, resume: bool, argv: list[str] | None, progress: bool) -> dict[str, Any]:
    """Train per ``cfg`` (``algo: dagger``) into the (locked) run folder ``run``; see the module docstring."""
    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    return train_feedback(cfg, run, resume, argv, progress, lambda: _Dagger(cfg, scenario))
