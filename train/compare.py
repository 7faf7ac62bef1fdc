"""Comparison of every controller kind under the same P0 Monte Carlo (``swarm compare``).

A comparison config (``configs/experiments/*.yaml``) names a scenario, the evaluation
(mode, runs, seed, layout seed) and a list of controllers. Each controller entry is one of

* ``spec: NAME_OR_PATH`` — a registered name (``stationary``, ``greedy``, ``screen``), a
  trajectory file, or a training run folder / model file (:func:`agents.resolve_controller`);
* ``optimize: {mode: P2, iters: 60, ...}`` — a Bernstein optimisation (:mod:`agents.optimizer`)
  run for the comparison's layout, cached in ``OUT/artifacts/<slug>/trajectory.npz``;
* ``train: {config: ppo_shared_small, set: [...]}`` — a ``swarm train`` run, cached in
  ``OUT/artifacts/<slug>/``.

Cached artefacts are reused when the command is run again on the same folder (an interrupted
comparison resumes; an interrupted training run resumes from its checkpoint). Every
controller is evaluated by :func:`train.evaluation.evaluate_controller` with the same seed and
layout: the comparison is paired (the same initial positions and the same random numbers).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from swarm_env import load_scenario

from .config import ConfigError, read_config
from .runs import atomic_write_text, make_run_dir, write_json

__all__ = ["CompareConfig", "load_compare_config", "run_comparison"]


class ControllerEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    label: str
    spec: str | None = None
    optimize: dict[str, Any] | None = None
    train: dict[str, Any] | None = None

    @model_validator(mode="after")
    def _one_source(self) -> ControllerEntry:
        given = [k for k in ("spec", "optimize", "train") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"controller {self.label!r}: give exactly one of spec, optimize, train (got {given or 'none'})")
        if self.train is not None and "config" not in self.train:
            raise ValueError(f"controller {self.label!r}: train needs a 'config' (name or path)")
        if self.train is not None and set(self.train) - {"config", "set"}:
            raise ValueError(f"controller {self.label!r}: train takes only 'config' and 'set', got {sorted(self.train)}")
        return self


class CompareConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "compare"
    scenario: str = "small_20v5"
    scenario_overrides: dict[str, Any] = {}
    mode: Literal["P0", "P1", "P2", "P3"] = "P0"
    runs: int = Field(200, ge=1)
    seed: int = Field(0, ge=0)
    layout_seed: int = Field(0, ge=0)
    controllers: list[ControllerEntry]
    optimize_defaults: dict[str, Any] = {}  # applied to every optimize entry (e.g. a smaller budget)
    train_set: list[str] = []  # --set items applied to every train entry (e.g. total_timesteps=2e4)

    @model_validator(mode="after")
    def _check(self) -> CompareConfig:
        load_scenario(self.scenario, **self.scenario_overrides)
        labels = [c.label for c in self.controllers]
        if len(set(labels)) != len(labels):
            raise ValueError(f"controllers: labels must be unique, got {labels}")
        return self


def load_compare_config(spec: str | os.PathLike[str] | dict[str, Any], overrides: list[str] | None = None) -> CompareConfig:
    data, source = read_config(spec, "experiments", "comparison", overrides, pattern="compare*.yaml")
    try:
        return CompareConfig(**data)
    except ValidationError as exc:
        lines = [f"{'.'.join(map(str, e['loc']))}: {e['msg'].removeprefix('Value error, ')}" for e in exc.errors()]
        raise ConfigError(f"invalid comparison config ({source}):\n  " + "\n  ".join(lines)) from None


def _slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")


def _optimized(entry: ControllerEntry, cfg: CompareConfig, folder: Path, log) -> str:
    from agents.optimizer import OptimizeConfig, optimize_trajectories

    target = folder / "trajectory.npz"
    if target.exists():
        log(f"  {entry.label}: reusing {target}")
        return str(target)
    folder.mkdir(parents=True, exist_ok=True)
    opts = {**cfg.optimize_defaults, **(entry.optimize or {})}
    ocfg = OptimizeConfig(scenario=cfg.scenario, layout_seed=cfg.layout_seed,
                          overrides=dict(cfg.scenario_overrides), **opts)
    res = optimize_trajectories(ocfg, checkpoint=folder / "checkpoint.npz", resume=(folder / "checkpoint.npz").exists(),
                                progress=True)
    res.trajectory.save(target)
    write_json(folder / "optimize.json", {"config": {k: v for k, v in vars(ocfg).items()}, "info": res.info,
                                          "wall_s": res.wall_s})
    return str(target)


def _trained(entry: ControllerEntry, cfg: CompareConfig, folder: Path, log) -> str:
    from .config import load_train_config
    from .training import train

    if (folder / "results.json").exists():
        log(f"  {entry.label}: reusing {folder}")
        return str(folder)
    assert entry.train is not None
    tcfg = load_train_config(entry.train["config"], [*cfg.train_set, *entry.train.get("set", [])])
    resume = (folder / "checkpoints" / "checkpoint.json").exists()
    train(tcfg, folder, resume=resume, progress=True)
    return str(folder)


def run_comparison(cfg: CompareConfig, out: str | Path, log=print) -> dict[str, Any]:
    """Build (or reuse) every controller, evaluate all on the same draws, write table and figure."""
    from agents import resolve_controller
    from swarm_env.plots import plot_comparison

    from .evaluation import evaluate_controller, summary

    out = Path(out)
    make_run_dir(out, {"compare": cfg.model_dump()}, seed=cfg.seed)
    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    rows: list[dict[str, Any]] = []
    for entry in cfg.controllers:
        folder = out / "artifacts" / _slug(entry.label)
        t0 = time.perf_counter()
        if entry.optimize is not None:
            spec = _optimized(entry, cfg, folder, log)
        elif entry.train is not None:
            spec = _trained(entry, cfg, folder, log)
        else:
            spec = entry.spec
        build_s = time.perf_counter() - t0
        ctrl = resolve_controller(spec, scenario)
        res = evaluate_controller(ctrl, scenario, mode=cfg.mode, runs=cfg.runs, seed=cfg.seed, layout_seed=cfg.layout_seed)
        row = {"label": entry.label, "source": spec, "build_s": build_s, **summary(res, curves=False)}
        rows.append(row)
        h = row["hvu_survival"]
        log(f"  {entry.label:<24} HVU survival {h['mean']:.3f} [{h['lo']:.3f}, {h['hi']:.3f}]")
        write_json(out / "comparison.json", {"config": cfg.model_dump(), "rows": rows})
    md = comparison_markdown(rows, cfg)
    atomic_write_text(out / "comparison.md", md)
    plot_comparison(rows, out / "comparison.png",
                    title=f"{scenario.name}: {cfg.mode} over {cfg.runs} runs (seed {cfg.seed}, layout {cfg.layout_seed})")
    log("\n" + md)
    return {"rows": rows, "markdown": md}


def comparison_markdown(rows: list[dict[str, Any]], cfg: CompareConfig) -> str:
    head = ("| controller | HVU survival at t_f (95 % CI) | attackers destroyed | defenders lost |\n"
            "|---|---|---|---|\n")

    def iv(d: dict[str, float], fmt: str) -> str:
        return f"{d['mean']:{fmt}} [{d['lo']:{fmt}}, {d['hi']:{fmt}}]"

    body = "".join(f"| {r['label']} | {iv(r['hvu_survival'], '.3f')} | {iv(r['attackers_destroyed'], '.2f')} | "
                   f"{iv(r['defenders_lost'], '.2f')} |\n" for r in rows)
    return (f"{cfg.scenario} ({cfg.mode}, {cfg.runs} runs, seed {cfg.seed}, layout seed {cfg.layout_seed}; "
            f"paired: same layout and draws for every controller)\n\n" + head + body)
