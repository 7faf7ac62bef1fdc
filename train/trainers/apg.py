"""Analytic policy gradients: ``swarm train`` with ``algo: apg`` (config section ``apg:``).

A :class:`agents.feedback.FeedbackPolicy` shared by the defenders is trained by backpropagation
through the differentiable simulator. Each iteration:

1. a batch of ``apg.layouts`` engagements starts from the defenders of ``env.layout_seed``
   (default 0) facing attacker layouts: the nominal one (``include_nominal``) and the next ones
   of a pool of ``apg.layout_pool`` training layouts (:func:`swarm_env.sim.rng.training_layout_seeds`,
   never the held-out seeds), cycled through in order;
2. :class:`agents.feedback.APGController` drives them from t = 0 to t_f in ``apg.mode`` (P2 by default)
   with ``Simulator.rollout(controller, log_hazard=True)``: a decision every ``action_repeat``
   physics steps, as in the environments (a residual base, a plan tracker, acts every step);
3. the loss is the optimiser's J, the mean over the batch of
   ``log H_0(t_f) - w_att log D(t_f) + w_def * defenders lost``
   (:func:`agents.optimizer.log_hazard_terms` / :func:`~agents.optimizer.log_hazard_objective`:
   one objective for plans and policies), computed in exact log space;
4. one Adam step, the gradient's global norm clipped to ``apg.grad_clip``, the learning rate on a
   cosine from ``apg.lr`` to ``apg.lr_final``.

Truncated windows (``apg.window = h``): the engagement is rolled out h physics steps at a time and
the state (and the held action) detached between windows, so no gradient runs across a window
boundary (the remedy of SHAC, Xu et al. 2022, for the exploding and noisy gradients of long
differentiable rollouts). The loss is still the whole engagement's J: its log-space pieces
(hazards, defenders lost) are summed over the windows, so each window's gradient is the true one
minus the paths through earlier windows' states. No critic is learned: the windows cover the whole
horizon, and the loss is evaluated at t_f.

The run folder is ``swarm train``'s (:mod:`train.trainers`): ``config.yaml``, ``command.txt``,
``versions.json``, a tqdm bar, TensorBoard in ``tb/run_1`` (``train/J``, ``train/log10_hazard``,
``train/grad_norm``, ``eval/*``), checkpoints every ``checkpoint.freq`` iterations (``ckpt_*_state.pt``:
policy and Adam state dicts and counters, read with ``weights_only=True``; ``checkpoint.json``),
``--resume`` after a kill (the iteration count, the optimiser, the layout sequence and the
TensorBoard run continue; a resumed run equals an uninterrupted one), the periodic P0 evaluation
through :func:`train.evaluation.evaluate_controller` with the best policy kept
(``best_policy.pt``, ``best.json``), ``eval_history.json`` with wall time and simulated
engagement-seconds, ``results.json``. The folder is a controller spec (:mod:`agents`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from agents.feedback import APGController
from agents.optimizer import all_flags_alive, log_hazard_objective, log_hazard_terms
from swarm_env import Scenario, Simulator, layout_set, load_scenario
from swarm_env.sim.kernels import log1mexp_of_log
from swarm_env.sim.model import LOG_ZERO
from swarm_env.sim.rng import training_layout_seeds

from ..config import TrainConfig
from .feedback_loop import FeedbackTrainer, layout_cycle, train_feedback

__all__ = ["APGBatches", "apg_loss", "batch_loss", "train_apg"]

STATE_FORMAT = "swarm-engage apg training state v1"


class APGBatches:
    """The attacker layouts of each iteration (a pure function of the iteration: resumable)."""

    def __init__(self, cfg: TrainConfig, scenario: Scenario, dtype: torch.dtype = torch.float32) -> None:
        a = cfg.apg
        self.layout_seed = cfg.env.layout_seed if cfg.env.layout_seed is not None else 0
        self.pool = training_layout_seeds(a.layout_pool, offset=cfg.seed)
        self.nominal = a.include_nominal
        self.size = a.layouts
        seeds = [self.layout_seed, *self.pool]
        att, self.defenders = layout_set(scenario, self.layout_seed, seeds, dtype=dtype)
        self._att = dict(zip(seeds, att, strict=True))

    def seeds(self, iteration: int) -> list[int]:
        return layout_cycle(self.layout_seed, self.pool, self.size, self.nominal, iteration)

    def attackers(self, iteration: int) -> torch.Tensor:
        return torch.stack([self._att[s] for s in self.seeds(iteration)])


def apg_loss(sim: Simulator, ctrl: APGController, window: int | None, w_attackers: float,
             w_defenders: float, n_max: int | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Roll ``ctrl`` from the simulator's state to t_f (or ``n_max`` steps); (B,) J and its terms.

    With ``window`` the state and the held action are detached every ``window`` physics steps;
    the hazards of the windows are combined in log space and the defenders' losses summed. The
    start may be any state (a P0 branch point: Q in {0, 1}); its Q enters D's weights.
    """
    st = sim.state
    remaining = int(sim.n_steps - int(st.step.max()))
    if n_max is not None:
        remaining = min(remaining, int(n_max))
    log_h0, log_att = [], []
    lost = torch.zeros_like(st.hvu_q)
    while remaining > 0:
        n = remaining if window is None else min(window, remaining)
        q_start = sim.state.defender_q
        r = sim.rollout(ctrl, n_steps=n, log_hazard=True)
        log_h0.append(r.hvu_log_hazard[-1])
        log_att.append(r.attacker_log_hazard)
        lost = lost + (q_start - r.defender_q[-1]).sum(-1)
        remaining -= n
        if remaining > 0:
            sim.set_state(sim.state.detach())
            ctrl.detach()
    log_q_att0 = torch.where(st.attacker_q > 0, st.attacker_q.clamp(min=1e-30).log(), LOG_ZERO)
    terms = log_hazard_terms(torch.logsumexp(torch.stack(log_h0), 0), torch.logsumexp(torch.stack(log_att), 0),
                             log_q_att0, lost)
    return log_hazard_objective(terms, w_attackers, w_defenders), terms


def batch_loss(j: torch.Tensor, terms: dict[str, torch.Tensor], keep: torch.Tensor | None, aggregate: str,
               w_attackers: float, w_defenders: float) -> torch.Tensor:
    """The scalar loss of a batch from its (B,) J and terms; ``keep`` (B,) 0/1 masks engagements out.

    ``"mean_log"``: the mean of the kept engagements' J. ``"log_mean"``: ``log mean_b (1 -
    exp(-H_0,b)) - w_att log mean_b D_b + w_def mean_b lost_b`` over the kept engagements, in log
    space (:func:`swarm_env.sim.kernels.log1mexp_of_log`): the gradient weights each engagement by its
    share of the batch's expected HVU losses (and kills), so engagements already safe, or already
    lost, do not pull the policy as hard as those in the balance.
    """
    if keep is None:
        keep = torch.ones_like(j)
    n = keep.sum().clamp(min=1.0)
    if aggregate == "mean_log":
        return (j * keep).sum() / n
    if aggregate != "log_mean":
        raise ValueError(f"apg.aggregate must be 'mean_log' or 'log_mean', got {aggregate!r}")
    on = keep > 0
    log_n = n.log()
    log_loss = torch.logsumexp(torch.where(on, log1mexp_of_log(terms["log_h0"]), LOG_ZERO), 0) - log_n
    log_kills = torch.logsumexp(torch.where(on, terms["log_d"], LOG_ZERO), 0) - log_n
    return log_loss - w_attackers * log_kills + w_defenders * (terms["lost"] * keep).sum() / n


def p0_branch(sim0: Simulator, sim: Simulator, ctrl: APGController, batches: APGBatches, cfg: TrainConfig,
              it: int) -> torch.Tensor:
    """Set ``sim`` (the differentiable mode) to where the policy takes a P0 realisation by a random time.

    The P0 draws and the branch time are pure functions of (seed, iteration), so a resumed run
    repeats them. Returns the (B,) weights of the engagements that still have something to decide
    (a living HVU and a living attacker at the branch point).
    """
    from dataclasses import replace

    import numpy as np

    every = ctrl.action_repeat or max(1, round(0.5 / sim.dt))
    last = max(0, (sim.n_steps - every) // every)
    k_s = int(np.random.default_rng([cfg.seed, it]).integers(0, last + 1)) * every  # a decision time
    sim0.reset(seed=[cfg.seed * 1_000_003 + it * sim0.batch_size + b for b in range(sim0.batch_size)],
               attacker_pos=batches.attackers(it), defender_pos=batches.defenders)
    ctrl.reset(sim0)
    if k_s:
        with torch.no_grad():
            sim0.rollout(ctrl, n_steps=k_s)
    st = sim0.state.detach()
    keep = ((st.hvu_q > 0) & st.attacker_alive.any(-1)).to(st.hvu_q.dtype)
    # the deterministic modes read Q (the realised flags); the HVU's log Q is counted from the branch
    st = replace(all_flags_alive(st), hvu_log_q=torch.zeros_like(st.hvu_log_q))
    sim.set_state(st)
    ctrl.detach()
    return keep


def _lr(cfg: TrainConfig, it: int) -> float:
    a = cfg.apg
    lo = a.lr if a.lr_final is None else a.lr_final
    return lo + 0.5 * (a.lr - lo) * (1.0 + math.cos(math.pi * it / max(1, a.iterations)))


class _APG(FeedbackTrainer):
    algo, state_format = "apg", STATE_FORMAT

    def __init__(self, cfg: TrainConfig, scenario: Scenario) -> None:
        a = self.a = cfg.apg
        self.cfg = cfg
        self.sc_train = scenario.replace(mode=a.mode)
        self.batches = APGBatches(cfg, self.sc_train)
        self.ctrl = APGController.from_config(cfg)
        self.opt = torch.optim.Adam(self.ctrl.policy.parameters(), lr=a.lr)
        self.sim = Simulator(self.sc_train, batch_size=a.layouts, seed=cfg.seed)
        self.sim0 = Simulator(scenario.replace(mode="P0"), batch_size=a.layouts, seed=cfg.seed) if a.branch_p0 else None

    def state(self) -> dict[str, Any]:
        return {"optimizer": self.opt.state_dict()}

    def load(self, data: dict[str, Any]) -> None:
        self.opt.load_state_dict(data["optimizer"])

    def step(self, it: int) -> tuple[dict[str, float], dict[str, str], float]:
        a, ctrl, sim, opt = self.a, self.ctrl, self.sim, self.opt
        for g in opt.param_groups:
            g["lr"] = _lr(self.cfg, it)
        if self.sim0 is None:
            sim.reset(attacker_pos=self.batches.attackers(it), defender_pos=self.batches.defenders)
            ctrl.reset(sim)
            keep = None
            j, terms = apg_loss(sim, ctrl, a.window, a.w_attackers, a.w_defenders)
        else:
            keep = p0_branch(self.sim0, sim, ctrl, self.batches, self.cfg, it)
            j, terms = apg_loss(sim, ctrl, a.window, a.w_attackers, a.w_defenders, n_max=a.branch_window)
        loss = batch_loss(j, terms, keep, a.aggregate, a.w_attackers, a.w_defenders)
        opt.zero_grad()
        loss.backward()
        if not all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in ctrl.policy.parameters()):
            raise FloatingPointError(f"iteration {it}: non-finite gradient (lower apg.lr or set apg.window)")
        gnorm = float(torch.nn.utils.clip_grad_norm_(ctrl.policy.parameters(), a.grad_clip))
        opt.step()
        eng_s = a.layouts * int(sim.state.step.max()) * sim.dt  # P0 to the branch point, then the window
        with torch.no_grad():
            lh = terms["log_h0"].detach().double()
            one_minus_q0 = float(-torch.expm1(-lh.exp()).mean())
            scalars = {"train/J": float(loss), "train/log10_hazard": float(lh.mean()) / math.log(10.0),
                       "train/one_minus_q0": one_minus_q0, "train/attackers_destroyed": float(terms["log_d"].exp().mean()),
                       "train/grad_norm": gnorm, "train/lr": opt.param_groups[0]["lr"]}
        return scalars, {"J": f"{scalars['train/J']:.4g}", "one_minus_q0": f"{one_minus_q0:.3g}"}, eng_s


def train_apg(cfg: TrainConfig, run: Path, resume: bool, argv: list[str] | None, progress: bool) -> dict[str, Any]:
    """Train per ``cfg`` (``algo: apg``) into the (locked) run folder ``run``; see the module docstring."""
    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    return train_feedback(cfg, run, resume, argv, progress, lambda: _APG(cfg, scenario))
