"""Comparison of every controller kind under the same P0 Monte Carlo (``swarm compare``).

A comparison config (``configs/experiments/*.yaml``) names a scenario, the evaluation
(mode, runs, seed, layout seed, and optionally a held-out layout set) and a list of controllers.
Each controller entry is one of

* ``spec: NAME_OR_PATH`` — a registered name (``stationary``, ``greedy``, ``screen``), a
  trajectory file, ``plan:PATH`` (tracking), ``mpc[:PATH]`` (re-planning), or a training run
  folder / model file (:func:`agents.resolve_controller`). ``@LABEL`` inside a spec stands for
  the artefact another (earlier) entry built, e.g. ``mpc:@Bernstein (P2)?iters=3``;
* ``optimize: {mode: P2, iters: 60, ...}`` — a Bernstein optimisation (:mod:`agents.optimizer`)
  run for the comparison's layout, cached in ``OUT/artifacts/<slug>/trajectory.npz``; with
  ``layouts: K`` a robust plan over K training layouts (optimised once). In the held-out setting
  an entry without ``layouts`` is optimised per held-out layout (all layouts in one batch,
  :func:`agents.optimizer.optimize_layouts`, cached in ``plans.npz``);
* ``train: {config: ppo_shared_small, set: [...]}`` — a ``swarm train`` run, cached in
  ``OUT/artifacts/<slug>/``.

Two settings. The fixed layout (the paper's): ``runs`` P0 realisations of ``layout_seed``.
Held-out layouts (``heldout_layouts: L``): the attackers of L held-out layout seeds
(:func:`swarm_env.sim.rng.heldout_layout_seeds`, never used to fit anything) against the defenders
of ``layout_seed``, ``runs`` P0 draws each. Every controller is evaluated by
:func:`train.evaluation.evaluate_controller` with the same seed and layouts: the comparison is
paired (the same initial positions and the same random numbers). Each row carries the compute
the controller spent: its one-time build, its per-layout build (a per-layout optimisation), and
its online compute per engagement (re-planning).

In P0 each row carries both HVU survival estimators of the same runs (the Bernoulli fraction and
the Rao-Blackwellised one, :mod:`swarm_env.sim.stats`) and the paired difference of its
Rao-Blackwellised per-run survivals to those of the best row, with a 95 % interval (over the
layouts in the held-out setting, over the runs otherwise): the one test to quote, far tighter
than "outside both intervals".

Every spec is checked before anything is built or evaluated; cached artefacts are reused when
the command is run again on the same folder (an interrupted comparison resumes; an interrupted
training run resumes from its checkpoint).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from swarm_env import load_scenario

from .config import ConfigError, format_validation_error, read_config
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
    heldout_layouts: int = Field(0, ge=0)  # L > 0: the held-out setting (runs = draws per layout)
    dtype: Literal["float32", "float64"] = "float32"
    controllers: list[ControllerEntry]
    optimize_defaults: dict[str, Any] = {}  # applied to every optimize entry (e.g. a smaller budget)
    train_set: list[str] = []  # --set items applied to every train entry (e.g. total_timesteps=2e4)

    @model_validator(mode="after")
    def _check(self) -> CompareConfig:
        load_scenario(self.scenario, **self.scenario_overrides)
        labels = [c.label for c in self.controllers]
        if len(set(labels)) != len(labels):
            raise ValueError(f"controllers: labels must be unique, got {labels}")
        for i, c in enumerate(self.controllers):
            for ref in _refs(c.spec):
                if ref not in labels[:i]:
                    raise ValueError(f"controller {c.label!r}: spec refers to @{ref}, which is not an earlier "
                                     f"entry's label (earlier: {labels[:i]})")
        return self

    @property
    def attacker_layouts(self) -> list[int] | None:
        from swarm_env.sim.rng import heldout_layout_seeds

        return heldout_layout_seeds(self.heldout_layouts) if self.heldout_layouts else None


def load_compare_config(spec: str | os.PathLike[str] | dict[str, Any], overrides: list[str] | None = None) -> CompareConfig:
    data, source = read_config(spec, "experiments", "comparison", overrides, pattern="compare*.yaml")
    try:
        return CompareConfig(**data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, "comparison", source, CompareConfig, overrides)) from None


def _slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")


_REF = re.compile(r"@([^?@]+?)(?=\?|$)")


def _refs(spec: str | None) -> list[str]:
    """Labels referred to as ``@LABEL`` in a spec (up to a ``?`` or the end)."""
    return [m.strip() for m in _REF.findall(spec or "")]


def _substitute(spec: str, built: dict[str, str]) -> str:
    return _REF.sub(lambda m: built[m.group(1).strip()], spec)


def check_specs(cfg: CompareConfig) -> None:
    """Resolve every plain spec (and parse every spec with references) before anything runs."""
    from agents import resolve_controller
    from agents.registry import split_options

    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    errors = []
    for c in cfg.controllers:
        if c.spec is None:
            continue
        try:
            if _refs(c.spec):
                split_options(c.spec)
            else:
                resolve_controller(c.spec, scenario)
        except (ValueError, FileNotFoundError) as exc:
            errors.append(f"controller {c.label!r}: {exc}")
    if errors:
        raise ConfigError("invalid controller spec(s), nothing was run:\n  " + "\n  ".join(errors))


def _optimized_per_layout(entry: ControllerEntry, cfg: CompareConfig, folder: Path, log,
                          progress: bool = True) -> tuple[Any, dict]:
    """Per-layout plans for the held-out set (one batched optimisation), as one controller."""
    import numpy as np
    import torch

    from agents.bernstein import basis
    from agents.optimizer import optimize_layouts
    from agents.trajectory import TrajectoryController

    target = folder / "plans.npz"
    layouts = cfg.attacker_layouts
    sc = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    if target.exists():
        log(f"  {entry.label}: reusing {target}")
        with np.load(target, allow_pickle=False) as z:
            cp, per_layout_s, cached = z["control_points"], float(z["wall_s_per_layout"]), z["layouts"].tolist()
        if cached != layouts:
            raise ConfigError(f"{target} holds plans for other layouts ({len(cached)} from seed {cached[0]}): "
                              "delete it or use another --out")
    else:
        folder.mkdir(parents=True, exist_ok=True)
        opts = {**cfg.optimize_defaults, **(entry.optimize or {})}
        allowed = {"mode", "order", "iters", "lr", "lr_final", "objective", "w_attackers", "w_defenders", "dtype"}
        bad = sorted(set(opts) - allowed)
        if bad:
            raise ConfigError(f"controller {entry.label!r}: optimize takes {sorted(allowed)} per layout, got {bad}")
        res = optimize_layouts(sc, layouts, layout_seed=cfg.layout_seed, progress=progress, **opts)
        cp, per_layout_s = res["control_points"], res["wall_s_per_layout"]
        import io

        from .runs import atomic_write_bytes

        buf = io.BytesIO()
        np.savez(buf, control_points=cp, layouts=np.asarray(layouts), wall_s_per_layout=np.asarray(per_layout_s),
                 t_final=np.asarray(sc.t_final))
        atomic_write_bytes(target, buf.getvalue())
        write_json(folder / "optimize.json", {k: v for k, v in res.items() if k != "control_points"})
    # positions on the grid for every engagement: layout l's plan repeated for its runs draws
    t = np.arange(sc.n_steps + 1) * sc.dt / sc.t_final
    grid = np.einsum("tj,lmjc->tlmc", basis(cp.shape[2] - 1, np.clip(t, 0, 1)), cp)
    grid = np.repeat(grid, cfg.runs if cfg.mode == "P0" else 1, axis=1)
    ctrl = TrajectoryController(torch.as_tensor(grid, dtype=torch.float64 if cfg.dtype == "float64" else torch.float32))
    return ctrl, dict(source=str(target), per_layout_build_s=per_layout_s)


def _optimized(entry: ControllerEntry, cfg: CompareConfig, folder: Path, log, progress: bool = True) -> str:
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
                                progress=progress)
    res.trajectory.save(target)
    write_json(folder / "optimize.json", {"config": {k: v for k, v in vars(ocfg).items()}, "info": res.info,
                                          "wall_s": res.wall_s})
    return str(target)


def _recorded_build_s(folder: Path) -> float | None:
    """The optimisation's or the training's own wall time when the artefact was built (also when it is
    reused now): ``optimize.json`` of an optimisation, ``results.json`` of a ``swarm train`` run."""
    import json

    for name, keys in (("optimize.json", ("wall_s",)), ("results.json", ("wall_s", "wall_s_this_session"))):
        try:
            data = json.loads((folder / name).read_text())
        except (OSError, ValueError):
            continue
        for key in keys:  # an SB3 run records its last session's time only
            if isinstance(data, dict) and isinstance(data.get(key), (int, float)):
                return float(data[key])
    return None


def _trained(entry: ControllerEntry, cfg: CompareConfig, folder: Path, log, progress: bool = True) -> str:
    from .config import load_train_config
    from .trainers import train

    if (folder / "results.json").exists():
        log(f"  {entry.label}: reusing {folder}")
        return str(folder)
    assert entry.train is not None
    tcfg = load_train_config(entry.train["config"], [*cfg.train_set, *entry.train.get("set", [])])
    resume = (folder / "checkpoints" / "checkpoint.json").exists()
    train(tcfg, folder, resume=resume, progress=progress)
    return str(folder)


def run_comparison(cfg: CompareConfig, out: str | Path, log=print, progress: bool = True) -> dict[str, Any]:
    """Build (or reuse) every controller, evaluate all on the same draws, write table and figure."""
    import torch

    from agents import resolve_controller
    from swarm_env.viz.plots import plot_comparison

    from .evaluation import evaluate_controller, summary

    check_specs(cfg)
    out = Path(out)
    scenario = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    make_run_dir(out, {"compare": cfg.model_dump(), "scenario": scenario.replace(mode=cfg.mode).to_dict()}, seed=cfg.seed)
    layouts = cfg.attacker_layouts
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    rows: list[dict[str, Any]] = []
    samples: list[Any] = []
    built: dict[str, str] = {}
    for entry in cfg.controllers:
        folder = out / "artifacts" / _slug(entry.label)
        t0 = time.perf_counter()
        extra: dict[str, Any] = {}
        ctrl = None
        per_layout = layouts is not None and entry.optimize is not None and "layouts" not in entry.optimize
        if per_layout:
            ctrl, extra = _optimized_per_layout(entry, cfg, folder, log, progress)
            spec = extra.pop("source")
        elif entry.optimize is not None:
            spec = _optimized(entry, cfg, folder, log, progress)
            extra["build_s"] = _recorded_build_s(folder)
        elif entry.train is not None:
            spec = _trained(entry, cfg, folder, log, progress)
            extra["build_s"] = _recorded_build_s(folder)
        else:
            spec = _substitute(entry.spec, built)
        built[entry.label] = spec
        build_s = time.perf_counter() - t0
        if ctrl is None:
            ctrl = resolve_controller(spec, scenario)
        res = evaluate_controller(ctrl, scenario, mode=cfg.mode, runs=cfg.runs, seed=cfg.seed,
                                  layout_seed=cfg.layout_seed, dtype=dtype, attacker_layouts=layouts)
        cost = res.get("controller_cost", {})
        row = {"label": entry.label, "source": spec, "build_s": 0.0 if per_layout else extra.get("build_s") or build_s,
               "per_layout_build_s": extra.get("per_layout_build_s", 0.0),
               "online_s_per_engagement": cost.get("replan_s_per_engagement", 0.0),
               **summary(res, curves=False)}
        rows.append(row)
        samples.append(res.get("per_run", {}).get("hvu_rb"))
        h = row["hvu_survival"]
        log(f"  {entry.label:<24} HVU survival {h['mean']:.3f} [{h['lo']:.3f}, {h['hi']:.3f}]")
        write_json(out / "comparison.json", {"config": cfg.model_dump(), "rows": rows})
    add_paired_differences(rows, samples, cfg.runs if layouts else None)
    write_json(out / "comparison.json", {"config": cfg.model_dump(), "rows": rows})
    md = comparison_markdown(rows, cfg)
    atomic_write_text(out / "comparison.md", md)
    where = (f"{cfg.heldout_layouts} held-out layouts x {cfg.runs} runs" if layouts
             else f"{cfg.runs} runs (seed {cfg.seed}, layout {cfg.layout_seed})")
    plot_comparison(rows, out / "comparison.png", title=f"{scenario.name}: {cfg.mode} over {where}")
    log("\n" + md)
    return {"rows": rows, "markdown": md}


def add_paired_differences(rows: list[dict[str, Any]], samples: list[Any], runs_per_layout: int | None) -> None:
    """Give every P0 row ``paired_difference_to_best`` (its Rao-Blackwellised per-run survivals minus
    the best row's, :func:`swarm_env.sim.stats.paired_difference`; clustered by layout when
    ``runs_per_layout`` is given) and ``best`` (the label of the reference row)."""
    import numpy as np

    from swarm_env.sim.stats import paired_difference

    have = [i for i, x in enumerate(samples) if x is not None]
    if not have:
        return
    best = max(have, key=lambda i: float(np.mean(samples[i])))
    for i in have:
        clusters = None if runs_per_layout is None else np.arange(len(samples[i])) // runs_per_layout
        rows[i]["paired_difference_to_best"] = paired_difference(samples[i], samples[best], clusters)
        rows[i]["best"] = rows[best]["label"]


def comparison_markdown(rows: list[dict[str, Any]], cfg: CompareConfig) -> str:
    def iv(d: dict[str, float], fmt: str) -> str:
        return f"{d['mean']:{fmt}} [{d['lo']:{fmt}}, {d['hi']:{fmt}}]"

    def secs(v: float) -> str:  # below 10 ms: nothing to speak of
        return "-" if not v or v < 0.01 else (f"{v:.0f}" if v >= 10 else f"{v:.2g}")

    def rb(r: dict[str, Any]) -> str:
        return iv(r["hvu_survival_rb"], ".3f") if "hvu_survival_rb" in r else "-"

    def diff(r: dict[str, Any]) -> str:
        d = r.get("paired_difference_to_best")
        return "-" if d is None else ("best" if r["label"] == r["best"] else iv(d, "+.3f"))

    head = ("| controller | HVU survival at t_f (95 % CI) | HVU survival, Rao-Blackwell | paired diff. to best | "
            "attackers destroyed | defenders lost | "
            "build, once (s) | build per layout (s) | online per engagement (s) |\n|---|---|---|---|---|---|---|---|---|\n")
    body = "".join(f"| {r['label']} | {iv(r['hvu_survival'], '.3f')} | {rb(r)} | {diff(r)} | "
                   f"{iv(r['attackers_destroyed'], '.2f')} | "
                   f"{iv(r['defenders_lost'], '.2f')} | {secs(r.get('build_s', 0.0))} | "
                   f"{secs(r.get('per_layout_build_s', 0.0))} | {secs(r.get('online_s_per_engagement', 0.0))} |\n"
                   for r in rows)
    if cfg.heldout_layouts:
        where = (f"{cfg.heldout_layouts} held-out attacker layouts x {cfg.runs} runs against the defenders of layout "
                 f"seed {cfg.layout_seed}; seed {cfg.seed}; paired: same layouts and draws for every controller; "
                 "interval: Wilson over all engagements")
    else:
        where = (f"{cfg.runs} runs, seed {cfg.seed}, layout seed {cfg.layout_seed}; paired: same layout and draws for "
                 "every controller")
    return f"{cfg.scenario} ({cfg.mode}, {where})\n\n" + head + body
