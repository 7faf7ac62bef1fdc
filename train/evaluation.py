"""Batched Monte Carlo evaluation of any controller (stationary, trajectory, heuristic, learned).

:func:`evaluate_controller` runs every realisation in **one batch** of the simulator. With a
``layout_seed`` all realisations start from the one layout ``initial_layout(scenario,
layout_seed)`` (the layout a trajectory was optimised for) and differ only in their P0 draws;
with ``layout_seed=None`` realisation b gets the seeded layout of engagement b. The P0 draws
depend only on ``seed`` (counter-based RNG), so two controllers evaluated with the same seeds see
the same layouts and the same random numbers: comparisons are paired.

In the deterministic modes (P1, P2, P3) one engagement per layout is run (there is no
randomness) and the "survival" figures are the model's probabilities: HVU survival = Q_0(t_f),
attackers destroyed = sum_i (1 - Q^A_i(t_f)), defenders lost = sum_k (1 - Q^D_k(t_f)); their
intervals collapse to the value.

The controller only needs the :class:`agents.base.Controller` interface (and optionally
``reset(sim)`` and ``open_loop``); evaluation never looks inside it.

P0 HVU survival is reported by two estimators of the same runs (:mod:`swarm_env.sim.stats`):
``hvu_survival`` is the fraction of runs whose HVU lives (Wilson interval) and
``hvu_survival_rb`` the Rao-Blackwellised mean of exp(hvu_log_q(t_f)), the HVU's conditional
survival given the realised path, unbiased with a smaller variance (``hvu_estimators`` has both
variances and the ratio of the interval widths). So that the estimate stays exact for
controllers that read the HVU's flag, in P0 the controller sees a living HVU (``hvu_blind``):
each run's path is then the same as the real one up to the HVU's death, so every run's HVU
outcome is the one it would have been; only what the defenders do after the HVU is lost can
differ (attackers destroyed and defenders lost count the engagement played on to t_f).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from swarm_env import Rollout, Scenario, Simulator, initial_layout, layout_set, load_scenario
from swarm_env.sim.stats import (
    SurvivalCurves,
    estimator_summary,
    mean_interval,
    rao_blackwell_survival,
    survival_curves,
    wilson_interval,
)

__all__ = ["HvuBlind", "check_batch", "evaluate_controller", "layout_set", "summary"]


class HvuBlind:
    """A controller that sees the HVU alive (P0 evaluation, module docstring): it passes every call
    on with ``hvu_q`` = 1 and ``hvu_alive`` = True, and every other attribute (``open_loop``,
    ``reset``, ``cost_summary``, ...) through unchanged."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller

    def __call__(self, state):
        from dataclasses import replace

        return self.controller(replace(state, hvu_q=torch.ones_like(state.hvu_q),
                                       hvu_alive=torch.ones_like(state.hvu_alive)))

    def __getattr__(self, name: str) -> Any:
        if name == "controller":  # not set yet (copying): no recursion
            raise AttributeError(name)
        return getattr(self.controller, name)  # layout_set: swarm_env.layout_set, re-exported


def check_batch(scenario: Scenario, batch: int, label: str, dtype: torch.dtype = torch.float32,
                record_positions: bool = False, what: str = "the batch", unit: str = "") -> None:
    """Refuse a batch of ``batch`` engagements of ``scenario`` that this machine's memory cannot hold
    (:mod:`train.limits`: a one-line error naming ``label``, e.g. ``--runs 1000000000000``, the estimate
    and the largest batch that fits), before anything is allocated."""
    from .limits import check_memory, rollout_bytes

    itemsize = torch.empty((), dtype=dtype).element_size()
    check_memory(label, batch, rollout_bytes(scenario, itemsize, record_positions), what, unit=unit)


def evaluate_controller(
    controller: Any,
    scenario: Scenario | str,
    mode: str = "P0",
    runs: int = 200,
    seed: int = 0,
    layout_seed: int | None = 0,
    *,
    dtype: torch.dtype = torch.float32,
    record_positions: bool = False,
    attacker_layouts: Sequence[int] | None = None,
    attacker_pos: torch.Tensor | None = None,
    defender_pos: torch.Tensor | None = None,
    hvu_blind: bool = True,
) -> dict[str, Any]:
    """Roll ``controller`` out in ``runs`` engagements (one batch) and summarise.

    Args:
        controller: anything with ``__call__(state)`` (see :class:`agents.base.Controller`), or
            None for stationary defenders.
        scenario: a :class:`Scenario` or a name / path for :func:`load_scenario`.
        mode: "P0" (Monte Carlo) or a deterministic mode "P1", "P2", "P3".
        runs: number of realisations (P0). In the deterministic modes the batch is 1 when a
            ``layout_seed`` is given (all realisations would be identical), else ``runs`` layouts.
        seed: seed of the simulator (P0 draws, and the layouts when ``layout_seed`` is None).
        layout_seed: one shared initial layout (``initial_layout(scenario, layout_seed)``), or None.
        dtype: simulator precision.
        record_positions: also return the positions (kept only for realisation 0, as numpy).
        attacker_layouts: a layout set: L seeds of attacker layouts (e.g. the held-out
            :func:`swarm_env.sim.rng.heldout_layout_seeds`), each against the defenders of
            ``layout_seed`` (our deployment is fixed, the swarm is not), ``runs`` realisations
            each: engagement ``l * runs + r`` is layout l's r-th realisation. The P0 draws depend
            only on ``seed``, so two controllers see the same layouts and draws (paired). The
            result gains ``layouts`` and ``hvu_survival_by_layout``; ``hvu_survival`` pools the
            L x runs engagements (Wilson), ``hvu_survival_layout_mean`` is the mean over layouts
            with a normal 95 % interval over the L layout means (layouts as the random effect).
        attacker_pos, defender_pos: one explicit initial layout, (N, 3) and (M, 3) (a task draw of
            :mod:`swarm_env.sim.tasks`), instead of ``layout_seed`` / ``attacker_layouts``.
        hvu_blind: in P0 the controller sees a living HVU (the module docstring: keeps the
            Rao-Blackwellised estimate exact for controllers that react to the HVU's death).

    Returns:
        A dict: ``scenario``, ``mode``, ``runs``, ``seed``, ``layout_seed``, ``hvu_survival``,
        ``attackers_destroyed``, ``defenders_lost`` (each ``{"mean", "lo", "hi"}``, 95 %; HVU:
        Wilson interval in P0), ``attackers_destroyed_fraction``, ``defenders_lost_fraction``,
        ``hvu_hazard`` (deterministic modes: -log Q_0(t_f), which does not underflow), ``wall_s``,
        ``curves`` (a :class:`SurvivalCurves`) and, when asked, ``positions`` (dict of numpy arrays
        of realisation 0: attacker_pos, defender_pos, attacker_q, defender_q, hvu_pos). In P0 also
        ``hvu_survival_rb`` (the Rao-Blackwellised estimate, normal interval over runs),
        ``hvu_estimators`` (:func:`swarm_env.sim.stats.estimator_summary`: both estimators, their
        per-run variances, the width ratio; layout-level intervals with ``attacker_layouts``) and
        ``per_run`` (numpy arrays ``hvu_alive``, ``hvu_rb``, ``attackers_destroyed``,
        ``defenders_lost``, the samples of the paired differences; dropped by :func:`summary`).
        :func:`summary` turns it into plain JSON.
    """
    sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    if mode not in ("P0", "P1", "P2", "P3"):
        raise ValueError(f"mode must be one of P0, P1, P2, P3, got {mode!r}")
    if isinstance(runs, bool) or int(runs) < 1:
        raise ValueError(f"runs must be a positive integer, got {runs!r}")
    runs = int(runs)
    sc = sc.replace(mode=mode)
    per_layout = runs if mode == "P0" else 1
    explicit = attacker_pos is not None or defender_pos is not None
    if explicit and (attacker_pos is None or defender_pos is None or attacker_layouts is not None):
        raise ValueError("attacker_pos and defender_pos go together, and not with attacker_layouts")
    if explicit:
        batch = per_layout
    elif attacker_layouts is not None:
        attacker_layouts = [int(s) for s in attacker_layouts]
        if not attacker_layouts:
            raise ValueError("attacker_layouts: give at least one layout seed")
        if layout_seed is None:
            raise ValueError("attacker_layouts needs a layout_seed (whose defenders face every attacker layout)")
        batch = per_layout * len(attacker_layouts)
    else:
        batch = runs if (mode == "P0" or layout_seed is None) else 1
    check_batch(sc, batch, f"an evaluation of {batch} engagements", dtype, record_positions)
    t0 = time.perf_counter()
    sim = Simulator(sc, batch_size=batch, seed=seed, dtype=dtype)
    if explicit:
        sim.reset(attacker_pos=torch.as_tensor(attacker_pos, dtype=dtype), defender_pos=torch.as_tensor(defender_pos, dtype=dtype))
    elif attacker_layouts is not None:
        att, dfd = layout_set(sc, layout_seed, attacker_layouts, per_layout, dtype=dtype)
        sim.reset(attacker_pos=att, defender_pos=dfd)
    elif layout_seed is not None:
        att, dfd = initial_layout(sc, layout_seed, dtype=dtype)
        sim.reset(attacker_pos=att, defender_pos=dfd)
    else:
        sim.reset()
    if controller is not None and hvu_blind and mode == "P0":
        controller = HvuBlind(controller)
    if controller is not None and hasattr(controller, "reset"):
        controller.reset(sim)
    with torch.no_grad():
        hist = sim.rollout(controller, record_positions=record_positions)
    wall = time.perf_counter() - t0
    out = _summarise(hist, sc, mode, batch, seed, layout_seed)
    out["wall_s"] = wall
    if attacker_layouts is not None:
        by = hist.hvu_q[-1].double().cpu().numpy().reshape(len(attacker_layouts), per_layout).mean(1)
        out["layouts"] = attacker_layouts
        out["runs_per_layout"] = per_layout
        out["hvu_survival_by_layout"] = [float(v) for v in by]
        out["hvu_survival_layout_mean"] = _interval(*mean_interval(by))
        if mode == "P0":
            clusters = np.repeat(np.arange(len(attacker_layouts)), per_layout)
            out["hvu_estimators"] = estimator_summary(out["per_run"]["hvu_alive"], out["per_run"]["hvu_rb"], clusters)
            rb = out["per_run"]["hvu_rb"].reshape(len(attacker_layouts), per_layout).mean(1)
            out["hvu_survival_rb_by_layout"] = [float(v) for v in rb]
    if mode == "P0":
        out["hvu_blind"] = bool(hvu_blind)
    cost = getattr(controller, "cost_summary", None)
    if callable(cost):
        out["controller_cost"] = cost()
    if record_positions:
        out["positions"] = dict(
            attacker_pos=hist.attacker_pos[:, 0].double().numpy(), defender_pos=hist.defender_pos[:, 0].double().numpy(),
            attacker_q=hist.attacker_q[:, 0].double().numpy(), defender_q=hist.defender_q[:, 0].double().numpy(),
            hvu_pos=hist.final.hvu_pos[0].double().numpy(),
        )
    return out


def _interval(mean: float, lo: float, hi: float) -> dict[str, float]:
    return {"mean": float(mean), "lo": float(lo), "hi": float(hi)}


def _summarise(hist: Rollout, sc: Scenario, mode: str, batch: int, seed: int, layout_seed: int | None) -> dict[str, Any]:
    hvu = hist.hvu_q[-1].double().numpy()  # (B,)
    att_lost = (1.0 - hist.attacker_q[-1].double()).sum(-1).numpy()  # (B,)
    def_lost = (1.0 - hist.defender_q[-1].double()).sum(-1).numpy()
    extra: dict[str, Any] = {}
    if mode == "P0":
        k = float(hvu.sum())
        hvu_iv = _interval(k / batch, *wilson_interval(k, batch))
        rb = rao_blackwell_survival(hist.hvu_log_q[-1])
        est = estimator_summary(hvu, rb)
        extra = dict(hvu_survival_rb=est["rao_blackwell"], hvu_estimators=est,
                     per_run=dict(hvu_alive=hvu, hvu_rb=rb, attackers_destroyed=att_lost, defenders_lost=def_lost))
    else:
        hvu_iv = _interval(*mean_interval(hvu))
    a_iv = _interval(*mean_interval(att_lost))
    d_iv = _interval(*mean_interval(def_lost))
    out: dict[str, Any] = dict(
        scenario=sc.name, mode=mode, runs=batch, seed=seed, layout_seed=layout_seed,
        n_attackers=sc.n_attackers, n_defenders=sc.n_defenders,
        hvu_survival=hvu_iv, attackers_destroyed=a_iv, defenders_lost=d_iv,
        attackers_destroyed_fraction=a_iv["mean"] / sc.n_attackers,
        defenders_lost_fraction=d_iv["mean"] / max(1, sc.n_defenders),
        **extra,
    )
    if mode != "P0":
        out["hvu_hazard"] = float(-hist.hvu_log_q[-1].double().mean())
        out["hvu_one_minus_q0"] = float(-np.mean(np.expm1(hist.hvu_log_q[-1].double().numpy())))
    out["curves"] = survival_curves(hist)
    return out


def summary(result: dict[str, Any], curves: bool = True) -> dict[str, Any]:
    """JSON-ready copy of an :func:`evaluate_controller` result (curves as lists, no positions)."""
    out = {k: v for k, v in result.items() if k not in ("curves", "positions", "per_run")}
    if curves and isinstance(result.get("curves"), SurvivalCurves):
        out["curves"] = result["curves"].to_dict()
    for k, v in list(out.items()):
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
    return out


def evaluate_training(ctrl: Any, cfg: Any, scenario: Any) -> dict[str, Any]:
    """The periodic evaluation of a training run (``cfg.eval``), as JSON: the one evaluation path,
    on the layouts the run trains from (``env.layout_seed``, else ``eval.layout_seed``)."""
    e = cfg.eval
    layout = cfg.env.layout_seed if cfg.env.layout_seed is not None else e.layout_seed
    res = evaluate_controller(ctrl, scenario, mode=e.mode, runs=e.episodes, seed=e.seed, layout_seed=layout)
    return summary(res, curves=False)
