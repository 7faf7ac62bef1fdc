"""Parameter sweeps (``swarm sweep``): many optimise / train / simulate-then-evaluate jobs, on one
machine or a Ray cluster, into one result table.

A sweep config (``configs/experiments/sweep_*.yaml``) names a **base** experiment, optional
**variants** of it (one heatmap panel each: e.g. stationary and optimised defenders), and the
parameter points: a **grid** (Cartesian product) and / or a list of **points**, each run for
``replicates`` seeds::

    name: sweep_ratios
    seed: 0                    # the sweep seed: every job's seed derives from it
    replicates: 1              # seeds per point (replicate r = 0 .. replicates - 1)
    seeding: paired            # per_job (default) | paired (see "Seeds")
    base:
      kind: simulate           # simulate | optimize_evaluate | train_evaluate | python
      scenario: small_20v5
      scenario_overrides: {}
      eval: {mode: P0, runs: 100}
      controller: stationary   # simulate: a resolve_controller spec
      optimize: {}             # optimize_evaluate: OptimizeConfig fields (mode, order, iters, ...)
      train: null              # train_evaluate: {config: NAME_OR_PATH, set: [KEY=VALUE, ...]}
      function: null           # python: "package.module:function" (a custom job)
    variants:                  # each is merged onto base (mappings merged, the rest replaced)
      - {label: stationary, controller: stationary}
      - {label: optimised, kind: optimize_evaluate, optimize: {mode: P2, order: 8, iters: 15}}
    grid: {sigma_ratio: [1.5, 4, 12], lambda_ratio: [2, 4, 8]}
    points: []                 # more points, each a mapping of parameters
    summary: {x: sigma_ratio, y: lambda_ratio}
    execution: {workers: null, max_retries: 2, threads_per_job: 1, retry_errors: true}

Parameters (the keys of ``grid`` and ``points``; an unknown one is a :class:`ConfigError`
naming it and the allowed ones):

* any scenario field by its flat name (``sigma_d``, ``lambda_a``, ``n_attackers``,
  ``n_defenders``, ``t_final`` ...; not ``name`` or ``mode``);
* ``sigma_ratio`` = sigma_d / sigma_a and ``lambda_ratio`` = lambda_d / lambda_a: applied to the
  point's sigma_a / lambda_a (the base scenario's unless the point sets them); every point's
  scenario is validated before anything runs, so a ratio that breaks max(lambda) * dt <= 1 is
  an error naming the point;
* ``eval.mode`` (P0 - P3) and ``eval.runs``: the evaluation;
* ``controller`` (simulate jobs);
* ``optimize.<field>``: an :class:`agents.optimizer.OptimizeConfig` field (``optimize.mode`` is
  the modelling mode the trajectory is optimised under; evaluation stays ``eval.mode``);
* ``train.<dotted key>``: a ``--set`` override of the training config (``train.algo_kwargs.
  learning_rate``, ``train.total_timesteps`` ...);
* ``arg.<name>``: a free argument, passed to ``python`` jobs in ``job["params"]``.

Jobs and seeds: a job is (variant, parameter point, replicate). Its canonical JSON (the
variant's resolved settings, the point, the replicate, the sweep seed) hashes to the **job id**;
the job's evaluation seed and layout seed derive from the job id (``seeding: per_job``) or from
the sweep seed and the replicate alone (``seeding: paired``: every point and variant of a
replicate sees the same initial layout and the same P0 random numbers, a paired comparison).
Neither depends on the order of the jobs or on the backend, so a job gives the same result
anywhere.

Results: ``OUT/results.csv``, one row per finished job, appended and flushed (fsync) as each
job finishes; finished rows are never rewritten. A job that raises is a row with
``status=error`` and the message; a worker that dies is retried (``max_retries`` times) and then
recorded as an error. On a re-run on the same folder the table is read first: jobs with an ``ok``
row are skipped, jobs with only ``error`` rows are run again (unless ``retry_errors: false``),
and readers keep the latest row per job id (:func:`read_results`). A half-written last line
(the process was killed mid-write) is cut off before appending. Per-job artefacts (trajectories,
training runs) live in ``OUT/jobs/<job_id>/``. ``summary.csv`` / ``summary.md`` /
``summary.png`` aggregate replicates per cell: the mean of the per-job P0 HVU survival and a
95 % interval (P0: Wilson on the pooled runs; deterministic modes: normal interval over
replicates).

Backends: ``local`` (a spawn-context process pool) and ``ray`` (Ray core tasks,
``ray.remote(max_retries=...)``; ``ray.init()`` locally or ``ray.init(address=...)``). Only the
driver writes the table.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import socket
import sys
import time
import traceback
from collections import defaultdict, deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from swarm_env import Scenario, ScenarioError, load_scenario

from .config import ConfigError, format_validation_error, read_config
from .limits import FIXED, SizeError, max_threads
from .runs import StopRequest, lock_run_dir, make_run_dir

__all__ = [
    "METRIC_COLUMNS",
    "NONDETERMINISTIC_COLUMNS",
    "SweepConfig",
    "aggregate",
    "expand_jobs",
    "load_sweep_config",
    "plot_heatmap",
    "read_results",
    "run_job",
    "run_sweep",
]

KINDS = ("simulate", "optimize_evaluate", "train_evaluate", "python")
RATIOS = ("sigma_ratio", "lambda_ratio")
_SCENARIO_PARAMS = tuple(f for f in Scenario.model_fields if f not in ("name", "mode"))
_OPT_EXCLUDED = {"scenario", "overrides", "layout_seed", "checkpoint_every", "time_limit"}
METRIC_COLUMNS = (
    "mode", "runs", "hvu_survival", "hvu_lo", "hvu_hi",
    "attackers_destroyed", "attackers_destroyed_lo", "attackers_destroyed_hi",
    "defenders_lost", "defenders_lost_lo", "defenders_lost_hi", "extra",
)
_HEAD_COLUMNS = ("job_id", "status", "label", "kind", "replicate", "seed", "layout_seed")
_TAIL_COLUMNS = ("error", "attempts", "wall_s", "worker", "backend", "finished_at")
#: columns that legitimately differ between two runs of the same job (timing, where it ran)
NONDETERMINISTIC_COLUMNS = frozenset({"attempts", "wall_s", "worker", "backend", "finished_at"})


def _optimize_fields() -> tuple[str, ...]:
    from agents.optimizer import OptimizeConfig

    return tuple(f.name for f in dataclasses.fields(OptimizeConfig) if f.name not in _OPT_EXCLUDED)


# -- config schema -------------------------------------------------------------------------------
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EvalSection(_Strict):
    mode: Literal["P0", "P1", "P2", "P3"] = "P0"
    runs: int = Field(100, ge=1)


class JobSpec(_Strict):
    """A base experiment (or a variant merged onto it): what one job does."""

    label: str | None = None
    kind: Literal["simulate", "optimize_evaluate", "train_evaluate", "python"] = "simulate"
    scenario: str = "small_20v5"
    scenario_overrides: dict[str, Any] = {}
    eval: EvalSection = EvalSection()
    controller: str = "stationary"
    optimize: dict[str, Any] = {}
    train: dict[str, Any] | None = None
    function: str | None = None

    @model_validator(mode="after")
    def _check(self) -> JobSpec:
        if "mode" in self.scenario_overrides:
            raise ValueError("scenario_overrides.mode: set the evaluation mode with eval.mode (and the optimisation "
                             "mode with optimize.mode), not the scenario's mode")
        if self.kind == "optimize_evaluate":
            allowed = _optimize_fields()
            unknown = sorted(set(self.optimize) - set(allowed))
            if unknown:
                raise ValueError(f"optimize: unknown field(s) {unknown}; allowed: {list(allowed)}")
        if self.kind == "train_evaluate":
            if not self.train or "config" not in self.train:
                raise ValueError("train: a train_evaluate job needs train: {config: NAME_OR_PATH, set: [...]}")
            extra = sorted(set(self.train) - {"config", "set"})
            if extra:
                raise ValueError(f"train: takes only 'config' and 'set', got {extra}")
        if self.kind == "python" and (not self.function or ":" not in self.function):
            raise ValueError("function: a python job needs function: 'package.module:function'")
        return self

    @property
    def display(self) -> str:
        if self.label:
            return self.label
        return {"simulate": self.controller, "optimize_evaluate": f"optimised ({self.optimize.get('mode', 'P2')})",
                "train_evaluate": f"trained ({self.train and self.train.get('config')})",
                "python": str(self.function)}[self.kind]


class SummarySection(_Strict):
    x: str | None = None  # default: the first grid parameter
    y: str | None = None  # default: the second grid parameter
    title: str | None = None


class ExecutionSection(_Strict):
    # default: os.cpu_count() (local), the cluster's CPUs (ray); at most 4 x this machine's cores
    workers: int | None = Field(None, ge=1, le=max_threads())
    max_retries: int = Field(2, ge=0, le=FIXED["retries"])  # re-runs of a job whose worker died
    threads_per_job: int = Field(1, ge=1, le=max_threads())  # torch intra-op threads in each job
    retry_errors: bool = True  # re-run jobs recorded as errors when the sweep is run again


class SweepConfig(_Strict):
    name: str = "sweep"
    seed: int = Field(0, ge=0)
    replicates: int = Field(1, ge=1)  # bounded by the jobs' count (FIXED["jobs"])
    seeding: Literal["per_job", "paired"] = "per_job"
    base: JobSpec = JobSpec()
    variants: list[dict[str, Any]] = []
    grid: dict[str, list[Any]] = {}
    points: list[dict[str, Any]] = []
    summary: SummarySection = SummarySection()
    execution: ExecutionSection = ExecutionSection()

    @field_validator("grid")
    @classmethod
    def _grid_lists(cls, v: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for k, vals in v.items():
            if not vals:
                raise ValueError(f"grid.{k}: give at least one value")
        return v

    @model_validator(mode="after")
    def _check(self) -> SweepConfig:
        n = self.job_count()  # before the grid's product is formed
        if n > FIXED["jobs"]:
            raise SizeError(f"sweep {self.name}: {n:,} jobs ({max(1, len(self.variants))} variant(s) x {self.point_count():,} point(s) x "
                             f"{self.replicates:,} replicate(s)): at most {FIXED['jobs']:,}; give fewer variants, grid values, "
                            "points or replicates")
        _validate_params(self)
        return self

    def point_count(self) -> int:
        """How many parameter points (the grid's product plus the explicit points), without forming them."""
        return max(1, (math.prod(len(v) for v in self.grid.values()) if self.grid else 0) + len(self.points))

    def job_count(self) -> int:
        """variants x points x replicates (an upper bound: duplicate points run once)."""
        return max(1, len(self.variants)) * self.point_count() * self.replicates

    def job_specs(self) -> list[JobSpec]:
        """The base, or each variant merged onto it (validated)."""
        if not self.variants:
            return [self.base]
        out = []
        for i, var in enumerate(self.variants):
            merged = _merge(self.base.model_dump(), var)
            try:
                out.append(JobSpec(**merged))
            except ValidationError as exc:
                raise ValueError("; ".join(f"variants.{i}.{_loc(e)}: {_msg(e)}" if _loc(e) else f"variants.{i}.{_msg(e)}"
                                           for e in exc.errors())) from None
        labels = [s.display for s in out]
        if len(set(labels)) != len(labels):
            raise ValueError(f"variants: labels must be unique, got {labels} (give each a label)")
        return out

    def parameter_points(self) -> list[dict[str, Any]]:
        """The grid's Cartesian product (in the grid's key order), then the explicit points."""
        keys = list(self.grid)
        pts = [dict(zip(keys, combo)) for combo in itertools.product(*(self.grid[k] for k in keys))] if keys else []
        pts += [dict(p) for p in self.points]
        return pts or [{}]

    def parameter_names(self) -> list[str]:
        names = list(self.grid)
        for p in self.points:
            names += [k for k in p if k not in names]
        return names


def _loc(e: dict[str, Any]) -> str:
    return ".".join(str(p) for p in e["loc"])


def _msg(e: dict[str, Any]) -> str:
    return e["msg"].removeprefix("Value error, ")


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def allowed_parameters() -> list[str]:
    return [*RATIOS, *_SCENARIO_PARAMS, "eval.mode", "eval.runs", "controller", "optimize.<field>",
            "train.<dotted key>", "arg.<name>"]


def _check_name(name: str, where: str) -> None:
    if name in RATIOS or name in _SCENARIO_PARAMS or name in ("eval.mode", "eval.runs", "controller"):
        return
    if name.startswith("optimize."):
        f = name.split(".", 1)[1]
        if f in _optimize_fields():
            return
        raise ValueError(f"{where}: unknown parameter {name!r}: optimize.<field> takes one of {list(_optimize_fields())}")
    if (name.startswith("train.") or name.startswith("arg.")) and len(name.split(".", 1)[1]) > 0:
        return
    if name in ("mode", "name"):
        hint = " (use eval.mode for the evaluation, optimize.mode for the optimisation)" if name == "mode" else ""
        raise ValueError(f"{where}: parameter {name!r} cannot be swept{hint}; allowed: {allowed_parameters()}")
    raise ValueError(f"{where}: unknown parameter {name!r}; allowed: {allowed_parameters()}")


def _validate_params(cfg: SweepConfig) -> None:
    for k in cfg.grid:
        _check_name(k, f"grid.{k}")
    for i, p in enumerate(cfg.points):
        if not isinstance(p, dict):
            raise ValueError(f"points.{i}: expected a mapping of parameters, got {p!r}")
        for k in p:
            _check_name(k, f"points.{i}.{k}")
    names = cfg.parameter_names()
    clash = sorted(set(names) & set(_HEAD_COLUMNS + METRIC_COLUMNS + _TAIL_COLUMNS))
    if clash:
        raise ValueError(f"parameters {clash} clash with result table columns")
    for axis in ("x", "y"):
        v = getattr(cfg.summary, axis)
        if v is not None and v not in names:
            raise ValueError(f"summary.{axis}: {v!r} is not a swept parameter (swept: {names})")
    for spec in cfg.job_specs():
        _check_points(cfg, spec)


def _check_points(cfg: SweepConfig, spec: JobSpec) -> None:
    """Build every point's scenario (and controller / training config) now, not in a worker."""
    try:
        base = load_scenario(spec.scenario, **spec.scenario_overrides)
    except ScenarioError as exc:
        raise ValueError(f"base.scenario / scenario_overrides ({spec.display}): {exc}") from None
    seen_train: set[str] = set()
    for i, point in enumerate(cfg.parameter_points()):
        where = _point_where(cfg, i)
        try:
            overrides, _ = _scenario_overrides(spec, point, base)
            base.replace(**overrides)
        except (ScenarioError, ValueError) as exc:
            raise ValueError(f"{where} {_fmt_point(point)} ({spec.display}): {exc}") from None
        ev = {**spec.eval.model_dump(), **{k.split(".", 1)[1]: v for k, v in point.items() if k.startswith("eval.")}}
        try:
            EvalSection(**ev)
        except ValidationError as exc:
            raise ValueError(f"{where} {_fmt_point(point)}: eval.{_loc(exc.errors()[0])}: {_msg(exc.errors()[0])}") from None
        if spec.kind == "simulate":
            ctrl = point.get("controller", spec.controller)
            if not isinstance(ctrl, str):
                raise ValueError(f"{where}: controller must be a string spec, got {ctrl!r}")
            from agents import resolve_controller

            try:
                resolve_controller(ctrl, base)
            except (ValueError, FileNotFoundError) as exc:
                raise ValueError(f"{where} ({spec.display}): controller: {exc}") from None
        if spec.kind == "train_evaluate":
            items = _train_items(spec, point, overrides={}, seed=0)
            key = json.dumps(items)
            if key not in seen_train:
                seen_train.add(key)
                from .config import load_train_config

                try:
                    load_train_config(_train_config_path(spec), items)
                except ConfigError as exc:
                    raise ValueError(f"{where} {_fmt_point(point)} ({spec.display}): train: {exc}") from None


def _point_where(cfg: SweepConfig, i: int) -> str:
    n_grid = math.prod(len(v) for v in cfg.grid.values()) if cfg.grid else 0
    return f"grid point {i}" if i < n_grid else f"points.{i - n_grid}"


def _fmt_point(point: dict[str, Any]) -> str:
    return "{" + ", ".join(f"{k}={v}" for k, v in point.items()) + "}"


def load_sweep_config(spec: str | os.PathLike[str] | dict[str, Any], overrides: list[str] | None = None) -> SweepConfig:
    """Load ``configs/experiments/NAME.yaml`` (by name or path) or a dict, apply ``--set`` items, validate.

    Raises:
        ConfigError: the message names the field (``grid.sigma_ratio``, ``points.2.lambda_d``,
            ``variants.1.optimize``, ``execution.workers`` ...).
    """
    data, source = read_config(spec, "experiments", "sweep", overrides, pattern="sweep*.yaml")
    try:
        return SweepConfig(**data)
    except ValidationError as exc:
        sizes = [e["ctx"]["error"] for e in exc.errors() if isinstance((e.get("ctx") or {}).get("error"), SizeError)]
        if sizes:  # a size above its bound: one line, as every other size (train.limits)
            raise sizes[0] from None
        raise ConfigError(format_validation_error(exc, "sweep", source, SweepConfig, overrides)) from None


# -- jobs ----------------------------------------------------------------------------------------
def _canonical(obj: Any) -> Any:
    """Numbers as floats (so 2 and 2.0 hash alike), mappings sorted by json.dumps."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (int, float)):
        return float(obj)
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    return str(obj)


def canonical_json(obj: Any) -> str:
    return json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"))


def derive_seed(*parts: Any) -> int:
    """A 31-bit seed from a stable hash of ``parts`` (never Python's salted ``hash``)."""
    digest = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def _scenario_overrides(spec: JobSpec, point: dict[str, Any], base: Scenario | None = None) -> tuple[dict[str, Any], Scenario]:
    base = base if base is not None else load_scenario(spec.scenario, **spec.scenario_overrides)
    over = dict(spec.scenario_overrides)
    over.update({k: v for k, v in point.items() if k in _SCENARIO_PARAMS})
    for ratio, field, ref in (("sigma_ratio", "sigma_d", "sigma_a"), ("lambda_ratio", "lambda_d", "lambda_a")):
        if ratio in point:
            if field in point:
                raise ValueError(f"{ratio} and {field} both set: give one")
            r = point[ratio]
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) or r < 0:
                raise ValueError(f"{ratio} = {r!r}: must be a finite number >= 0")
            over[field] = float(r) * float(over.get(ref, getattr(base, ref)))
    return over, base


def _train_config_path(spec: JobSpec) -> str:
    assert spec.train is not None
    return str(spec.train["config"])


def _train_items(spec: JobSpec, point: dict[str, Any], overrides: dict[str, Any], seed: int) -> list[str]:
    items = [str(s) for s in (spec.train or {}).get("set", [])]
    for k, v in point.items():
        if k.startswith("train."):
            items.append(f"{k.split('.', 1)[1]}={json.dumps(v)}")
    if overrides:
        items += [f"scenario={json.dumps(spec.scenario)}", f"scenario_overrides={json.dumps(overrides)}"]
    return items


def expand_jobs(cfg: SweepConfig, out: str | Path | None = None) -> list[dict[str, Any]]:
    """Every job of the sweep as a plain, picklable dict (variants x points x replicates, in that order).

    Each job has ``job_id`` (a hash of its canonical definition and the sweep seed), ``seed`` and
    ``layout_seed`` (derived, see the module docstring), the resolved ``scenario_overrides``,
    the evaluation, the kind's settings, the ``params`` of its point and its ``job_dir``
    (``OUT/jobs/<job_id>``, absolute, when ``out`` is given). Duplicate jobs (a point listed twice)
    appear once.
    """
    jobs: list[dict[str, Any]] = []
    seen: set[str] = set()
    points = cfg.parameter_points()
    for spec in cfg.job_specs():
        base = load_scenario(spec.scenario, **spec.scenario_overrides)
        for point in points:
            over, _ = _scenario_overrides(spec, point, base)
            ev = {**spec.eval.model_dump(), **{k.split(".", 1)[1]: v for k, v in point.items() if k.startswith("eval.")}}
            ev["runs"] = int(ev["runs"])
            definition: dict[str, Any] = {
                "kind": spec.kind, "label": spec.display, "scenario": spec.scenario, "scenario_overrides": over,
                "eval": ev, "params": point,
            }
            if spec.kind == "simulate":
                definition["controller"] = point.get("controller", spec.controller)
            elif spec.kind == "optimize_evaluate":
                opt = dict(spec.optimize)
                opt.update({k.split(".", 1)[1]: v for k, v in point.items() if k.startswith("optimize.")})
                definition["optimize"] = opt
            elif spec.kind == "train_evaluate":
                definition["train"] = {"config": _train_config_path(spec), "set": _train_items(spec, point, {}, 0)}
            else:
                definition["function"] = spec.function
            for rep in range(cfg.replicates):
                body = {**definition, "replicate": rep}
                job_id = hashlib.sha256(canonical_json({"sweep_seed": cfg.seed, "seeding": cfg.seeding, **body})
                                        .encode()).hexdigest()[:16]
                if job_id in seen:
                    continue
                seen.add(job_id)
                if cfg.seeding == "paired":
                    seed, layout = derive_seed(cfg.seed, rep, "eval"), derive_seed(cfg.seed, rep, "layout")
                else:
                    seed, layout = derive_seed(job_id, "eval"), derive_seed(job_id, "layout")
                job = {"job_id": job_id, **copy.deepcopy(body), "seed": seed, "layout_seed": layout,
                       "threads": cfg.execution.threads_per_job}
                if out is not None:
                    job["job_dir"] = str((Path(out) / "jobs" / job_id).resolve())
                jobs.append(job)
    return jobs


# -- running one job (in a worker) ---------------------------------------------------------------
def _interval_cols(prefix: str, d: dict[str, float] | float | None) -> dict[str, Any]:
    if d is None:
        return {prefix: "", f"{prefix}_lo": "", f"{prefix}_hi": ""}
    if not isinstance(d, dict):
        d = {"mean": float(d), "lo": float(d), "hi": float(d)}
    return {prefix: d["mean"], f"{prefix}_lo": d.get("lo", d["mean"]), f"{prefix}_hi": d.get("hi", d["mean"])}


def _metrics(res: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    hvu = _interval_cols("hvu_survival", res.get("hvu_survival"))
    row: dict[str, Any] = {"mode": res.get("mode", ""), "runs": res.get("runs", ""),
                           "hvu_survival": hvu["hvu_survival"], "hvu_lo": hvu["hvu_survival_lo"],
                           "hvu_hi": hvu["hvu_survival_hi"]}
    row.update(_interval_cols("attackers_destroyed", res.get("attackers_destroyed")))
    row.update(_interval_cols("defenders_lost", res.get("defenders_lost")))
    row["extra"] = json.dumps(extra, sort_keys=True) if extra else ""
    return row


def _evaluate(ctrl: Any, sc: Scenario, job: dict[str, Any]) -> dict[str, Any]:
    from .evaluation import evaluate_controller

    return evaluate_controller(ctrl, sc, mode=job["eval"]["mode"], runs=job["eval"]["runs"], seed=job["seed"],
                               layout_seed=job["layout_seed"])


def _run_simulate(job: dict[str, Any], sc: Scenario) -> tuple[dict[str, Any], dict[str, Any]]:
    from agents import resolve_controller

    return _evaluate(resolve_controller(job["controller"], sc), sc, job), {}


def _run_optimize(job: dict[str, Any], sc: Scenario) -> tuple[dict[str, Any], dict[str, Any]]:
    from agents import resolve_controller
    from agents.optimizer import OptimizeConfig, optimize_trajectories

    opts = dict(job["optimize"])
    if "starts" in opts:
        opts["starts"] = tuple(opts["starts"])
    ocfg = OptimizeConfig(scenario=job["scenario"], layout_seed=job["layout_seed"],
                          overrides=dict(job["scenario_overrides"]), **opts)
    res = optimize_trajectories(ocfg, progress=False)
    folder = Path(job.get("job_dir") or Path.cwd() / "jobs" / job["job_id"])
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / "trajectory.npz"
    res.trajectory.save(target)
    ctrl = resolve_controller(str(target), sc)
    ev = _evaluate(ctrl, sc, job)
    extra = {"optimize_mode": ocfg.mode, "optimize_one_minus_q0": float(res.info.get("one_minus_q0", float("nan"))),
             "optimize_objective": float(res.info.get("objective", float("nan")))}
    return ev, extra


def _run_train(job: dict[str, Any], sc: Scenario) -> tuple[dict[str, Any], dict[str, Any]]:
    import shutil

    from agents import resolve_controller

    from .config import load_train_config
    from .trainers import train

    items = [*job["train"]["set"], f"seed={job['seed']}", f"torch_threads={job.get('threads', 1)}",
             f"scenario={json.dumps(job['scenario'])}", f"scenario_overrides={json.dumps(job['scenario_overrides'])}"]
    tcfg = load_train_config(job["train"]["config"], items)
    run = Path(job.get("job_dir") or Path.cwd() / "jobs" / job["job_id"]) / "run"
    if run.exists():  # a run interrupted earlier: start it again (a resumed SB3 run is not bit-identical)
        shutil.rmtree(run)
    res = train(tcfg, run, progress=False, argv=["swarm", "sweep", job["job_id"]])
    ev = _evaluate(resolve_controller(str(run), sc), sc, job)
    return ev, {"timesteps": int(res.get("timesteps", 0))}


def _run_python(job: dict[str, Any], sc: Scenario) -> tuple[dict[str, Any], dict[str, Any]]:
    import importlib

    mod, _, attr = job["function"].partition(":")
    fn = getattr(importlib.import_module(mod), attr)
    out = dict(fn(job))
    extra = out.pop("extra", {}) or {}
    return out, extra


_RUNNERS: dict[str, Callable[[dict[str, Any], Scenario], tuple[dict[str, Any], dict[str, Any]]]] = {
    "simulate": _run_simulate, "optimize_evaluate": _run_optimize, "train_evaluate": _run_train, "python": _run_python,
}


def _base_row(job: dict[str, Any]) -> dict[str, Any]:
    row = {k: job[k] for k in ("job_id", "label", "kind", "replicate", "seed", "layout_seed")}
    row.update(job["params"])
    return row


def error_row(job: dict[str, Any], message: str, attempts: int = 1) -> dict[str, Any]:
    """The row of a job that failed (raised, or its worker died too often)."""
    return {**_base_row(job), "status": "error", "error": message, "attempts": attempts,
            "worker": "", "wall_s": "", "finished_at": time.time()}


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Run one job and return its result row. Never raises: an exception becomes ``status=error``."""
    import torch

    torch.set_num_threads(int(job.get("threads", 1)))
    t0 = time.perf_counter()
    try:
        sc = load_scenario(job["scenario"], **job["scenario_overrides"])
        res, extra = _RUNNERS[job["kind"]](job, sc)
        row = {**_base_row(job), "status": "ok", **_metrics(res, extra), "error": ""}
    except Exception as exc:
        tb = traceback.format_exc(limit=-3).strip().replace("\n", " | ")
        row = {**_base_row(job), "status": "error", "error": f"{type(exc).__name__}: {exc} [{tb}]"}
    row.update(wall_s=round(time.perf_counter() - t0, 3), worker=f"{socket.gethostname()}:{os.getpid()}",
               finished_at=time.time())
    return row


# -- result table --------------------------------------------------------------------------------
def table_columns(cfg: SweepConfig) -> list[str]:
    return [*_HEAD_COLUMNS, *cfg.parameter_names(), *METRIC_COLUMNS, *_TAIL_COLUMNS]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


class ResultTable:
    """The append-only CSV of a sweep (only the driver writes it).

    Opening cuts a half-written last line off; every :meth:`append` writes one full line,
    flushes and fsyncs, so a kill loses at most the row being written, never a finished one.
    """

    def __init__(self, path: str | Path, columns: list[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size > 0:
            data = self.path.read_bytes()
            if not data.endswith(b"\n"):
                cut = data.rfind(b"\n") + 1
                with open(self.path, "r+b") as fh:
                    fh.truncate(cut)
            with open(self.path, newline="") as fh:
                header = next(csv.reader(fh), None)
            if header is not None and header != self.columns:
                raise ValueError(f"{self.path}: written by a sweep with other columns {header}; this config has "
                                 f"{self.columns}. Use a new --out for a different sweep")
            if header is None:
                self.path.write_text("")
        self._fh = open(self.path, "a", newline="")
        if self.path.stat().st_size == 0:
            self._write_line(self.columns)

    def _write_line(self, values: list[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        self._fh.write(buf.getvalue())
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def append(self, row: dict[str, Any]) -> None:
        self._write_line([_cell(row.get(c)) for c in self.columns])

    def close(self) -> None:
        self._fh.close()


_NUMERIC = {"replicate", "seed", "layout_seed", "runs", "attempts", "wall_s", "finished_at", "hvu_survival", "hvu_lo",
            "hvu_hi", "attackers_destroyed", "attackers_destroyed_lo", "attackers_destroyed_hi", "defenders_lost",
            "defenders_lost_lo", "defenders_lost_hi"}


def _parse(v: str) -> Any:
    if v == "":
        return None
    try:
        f = float(v)
    except ValueError:
        return v
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f


def read_results(path: str | Path, latest: bool = True) -> list[dict[str, Any]]:
    """Rows of a sweep table (numbers parsed); with ``latest`` only the last row of each job id."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        text = fh.read()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    rows = []
    for raw in reader:
        if None in raw or any(v is None for v in raw.values()):
            continue  # a damaged line
        rows.append({k: _parse(v) for k, v in raw.items()})
    if not latest:
        return rows
    last: dict[str, dict[str, Any]] = {}
    for r in rows:
        last.pop(r["job_id"], None)
        last[r["job_id"]] = r
    return list(last.values())


# -- backends ------------------------------------------------------------------------------------
def _die_with_parent(parent: int) -> None:
    """End this worker process when the driver ``parent`` dies, ``kill -9`` included.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` makes the kernel kill the worker as its parent
    goes. Everywhere (and should the parent thread that forked it end first): a daemon thread
    polls the parent pid once a second and exits the process when the worker has been re-parented.
    """
    import threading

    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the driver died before the line above
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="swarm-sweep-parent-watchdog", daemon=True).start()


def _init_worker(threads: int, parent: int | None = None) -> None:
    import signal

    import torch

    # Ctrl-C is the driver's (train.runs.StopRequest: no new jobs, the running ones finish and are recorded);
    # a worker ends with its driver (_die_with_parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    if parent is not None:
        _die_with_parent(parent)
    torch.set_num_threads(threads)


def run_local(jobs: list[dict[str, Any]], on_row: Callable[[dict[str, Any]], None], workers: int | None = None,
              max_retries: int = 2, log: Callable[[str], None] = print, stop: Any = None) -> None:
    """A spawn-context process pool with ``workers`` processes (default ``os.cpu_count()``).

    ``stop``: a :class:`train.runs.StopRequest`; once it is requested (Ctrl-C) no job is started, the
    running ones finish and are recorded, then KeyboardInterrupt.

    At most ``workers`` jobs are in flight, so when a worker process dies (the pool breaks) only
    the jobs that were running are charged an attempt; they are re-run in a fresh pool, up to
    ``max_retries`` times, then recorded as errors.
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    workers = workers or os.cpu_count() or 1
    ctx = mp.get_context("spawn")
    queue = deque(jobs)
    attempts: dict[str, int] = defaultdict(int)
    threads = max((int(j.get("threads", 1)) for j in jobs), default=1)
    while queue:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(queue)), mp_context=ctx, initializer=_init_worker,
                                   initargs=(threads, os.getpid()))
        running: dict[Any, dict[str, Any]] = {}
        broken = False
        try:
            while (queue or running) and not broken:
                if stop is not None and stop.requested and not running:
                    raise KeyboardInterrupt
                while queue and len(running) < workers and not (stop is not None and stop.requested):
                    job = queue.popleft()
                    attempts[job["job_id"]] += 1
                    try:
                        running[pool.submit(run_job, job)] = job
                    except BrokenProcessPool:
                        queue.appendleft(job)
                        attempts[job["job_id"]] -= 1
                        broken = True
                        break
                if broken or not running:
                    continue
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    job = running.pop(fut)
                    try:
                        row = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        _retry_or_fail(job, attempts, max_retries, queue, on_row, log)
                        continue
                    except Exception as exc:  # e.g. an unpicklable result
                        row = error_row(job, f"{type(exc).__name__}: {exc}", attempts[job["job_id"]])
                    row["attempts"] = attempts[job["job_id"]]
                    on_row(row)
            if broken:  # every other running job died with the pool: charge and requeue them
                for fut, job in list(running.items()):
                    try:
                        row = fut.result(timeout=0)
                        row["attempts"] = attempts[job["job_id"]]
                        on_row(row)
                    except Exception:
                        _retry_or_fail(job, attempts, max_retries, queue, on_row, log)
                running.clear()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=not broken, cancel_futures=True)


def _retry_or_fail(job: dict[str, Any], attempts: dict[str, int], max_retries: int, queue: deque,
                   on_row: Callable[[dict[str, Any]], None], log: Callable[[str], None]) -> None:
    n = attempts[job["job_id"]]
    if n > max_retries:
        on_row(error_row(job, f"WorkerDied: the worker process died {n} times (max_retries={max_retries})", n))
    else:
        log(f"  job {job['job_id']}: its worker process died (attempt {n}); retrying")
        queue.appendleft(job)


_SHIP_EXCLUDES = (".git", ".venv", "runs", "docs", "**/__pycache__", "*.png", "*.npz", "*.zip", ".pytest_cache",
                  ".ruff_cache")


@contextlib.contextmanager
def ray_session(address: str | None = None, workers: int | None = None):
    """Ray for the block: joins the cluster at ``address`` (this checkout shipped as the runtime_env
    ``working_dir``), or starts a local Ray with ``workers`` CPUs and shuts it down afterwards; an
    already initialised Ray is used as it is.

    Raises:
        ValueError: Ray is not installed, or no cluster answers at ``address`` (one line, what to do).
    """
    try:
        import ray
    except ImportError:
        raise ValueError("the ray backend needs Ray: pip install 'swarm-engage[ray]' (or pip install 'ray>=2.9')") from None
    started = False
    if not ray.is_initialized():
        here = Path(__file__).resolve().parent.parent
        kwargs: dict[str, Any] = dict(logging_level="WARNING", log_to_driver=True)
        if address:
            # other nodes: ship this checkout's code (the nodes need the dependencies installed)
            kwargs["runtime_env"] = {"working_dir": str(here), "excludes": list(_SHIP_EXCLUDES)}
            try:
                ray.init(address=address, **kwargs)
            except ConnectionError as exc:
                first = (str(exc).strip().splitlines() or [""])[0]
                raise ValueError(f"--address {address}: no Ray cluster answers there ({first}); start one (`ray start "
                                 "--head` on its head node) or leave --address out for a local Ray") from None
        else:
            # a local Ray: workers see the driver's import path (e.g. test modules for python jobs)
            paths = [str(here), *[p for p in sys.path if p and Path(p).is_dir()]]
            kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": os.pathsep.join(dict.fromkeys(paths))}}
            ray.init(num_cpus=workers or os.cpu_count() or 1, object_store_memory=256 * 2**20,
                     include_dashboard=False, **kwargs)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def run_ray(jobs: list[dict[str, Any]], on_row: Callable[[dict[str, Any]], None], address: str | None = None,
            workers: int | None = None, max_retries: int = 2, log: Callable[[str], None] = print) -> None:
    """Ray core tasks, one per job (``num_cpus=1``, ``max_retries``: Ray re-runs a task whose
    worker died). ``ray.init(address=...)`` joins a running cluster (this checkout is shipped to
    it as the runtime_env ``working_dir``; the nodes need the dependencies, e.g. the same
    venv); without an address a local Ray starts with ``workers`` CPUs (default
    ``os.cpu_count()``) and is shut down at the end. All tasks are submitted at once; Ray
    runs as many as the cluster has CPUs and ``ray.wait`` hands back each row as it finishes.
    """
    with ray_session(address, workers) as ray:
        log(f"  ray: {ray.cluster_resources().get('CPU', 0):g} CPUs in the cluster")
        task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(run_job)
        pending = {task.remote(job): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            more, _ = ray.wait([r for r in pending if r not in ready], num_returns=len(pending) - len(ready), timeout=0)
            for ref in [*ready, *more]:
                job = pending.pop(ref)
                try:
                    row = ray.get(ref)
                    row["attempts"] = 1
                except ray.exceptions.RayError as exc:
                    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    row = error_row(job, f"WorkerDied: {type(exc).__name__}: {msg} (max_retries={max_retries})",
                                    max_retries + 1)
                on_row(row)


# -- the sweep -----------------------------------------------------------------------------------
_DEFINITION = ("seed", "replicates", "seeding", "base", "variants", "grid", "points")


def _check_same_definition(cfg: SweepConfig, out: Path) -> None:
    """Refuse a sweep whose jobs differ from the sweep already in ``out`` (nothing written yet).

    The job-defining fields are compared with the folder's ``config.yaml``; the name, summary and
    execution settings (workers, retries) may change between runs of the same sweep.
    """
    import yaml

    cfg_file = out / "config.yaml"
    if not cfg_file.exists():
        return
    try:
        old = (yaml.safe_load(cfg_file.read_text()) or {}).get("sweep")
    except (yaml.YAMLError, AttributeError) as exc:
        raise ValueError(f"{cfg_file}: unreadable ({exc}); use a new --out") from None
    if not isinstance(old, dict):
        raise ValueError(f"{cfg_file}: not a sweep's run folder; use a new --out")
    new = cfg.model_dump()
    diff = [k for k in _DEFINITION if canonical_json(old.get(k)) != canonical_json(new.get(k))]
    if diff:
        raise ValueError(f"{out} holds another sweep (it differs in {', '.join(diff)}); nothing was written. Use a new "
                         "--out for a different sweep, or the folder's own config.yaml to continue it")


def run_sweep(cfg: SweepConfig, out: str | Path, backend: Literal["local", "ray"] = "local", address: str | None = None,
              workers: int | None = None, max_retries: int | None = None, summary: bool = True,
              log: Callable[[str], None] = print, argv: list[str] | None = None,
              progress: bool = False) -> dict[str, Any]:
    """Run the sweep's missing jobs on ``backend`` into ``out`` (resuming whatever is there).

    ``progress``: a bar over the jobs (the line of each finished job is printed above it); without it,
    only the line of each finished job. Every finished job's row is in ``results.csv`` at once, so an
    interrupted sweep (Ctrl-C) loses only the jobs that were running: the same call runs the rest.

    Returns ``{"total", "skipped", "ran", "ok", "errors", "wall_s", "backend"}``.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    out = Path(out).resolve()
    workers = workers or cfg.execution.workers
    retries = cfg.execution.max_retries if max_retries is None else max_retries
    with lock_run_dir(out, "sweep", ".sweep.lock"), \
            (ray_session(address, workers) if backend == "ray" and address else contextlib.nullcontext()):
        # (a cluster is joined first: an --address without one fails before anything is written)
        _check_same_definition(cfg, out)
        table_path = out / "results.csv"
        table = ResultTable(table_path, table_columns(cfg))  # refuses other columns before anything is written
        try:
            make_run_dir(out, {"sweep": cfg.model_dump()}, argv=argv, seed=cfg.seed)
            jobs = expand_jobs(cfg, out)
            done_rows = read_results(table_path)
            finished = {r["job_id"] for r in done_rows if r["status"] == "ok" or not cfg.execution.retry_errors}
            todo = [j for j in jobs if j["job_id"] not in finished]
            skipped = len(jobs) - len(todo)
            log(f"sweep {cfg.name}: {len(jobs)} jobs, {skipped} already finished, running {len(todo)} on {backend}")
            counts = {"ok": 0, "error": 0}
            t0 = time.perf_counter()
            from tqdm.auto import tqdm

            bar = tqdm(total=len(todo), desc=f"sweep {cfg.name}", unit="job", disable=not (progress and todo))
            say = bar.write if (progress and todo and log is print) else log

            def on_row(row: dict[str, Any]) -> None:
                row["backend"] = backend
                table.append(row)
                counts[row["status"]] += 1
                n = counts["ok"] + counts["error"]
                h = row.get("hvu_survival")
                what = f"HVU survival {h:.3f}" if isinstance(h, float) else f"error: {str(row.get('error'))[:160]}"
                say(f"  [{n}/{len(todo)}] {row['label']} {_fmt_point({k: row.get(k) for k in cfg.parameter_names()})} "
                    f"rep {row['replicate']}: {what}")
                bar.update(1)

            if todo:
                if backend == "local":
                    with StopRequest("sweep") as stop:  # Ctrl-C: the running jobs finish and are recorded
                        run_local(todo, on_row, workers=workers, max_retries=retries, log=say, stop=stop)
                else:
                    run_ray(todo, on_row, address=address, workers=workers, max_retries=retries, log=say)
        finally:
            table.close()
            with contextlib.suppress(NameError):
                bar.close()
        wall = time.perf_counter() - t0
        log(f"sweep {cfg.name}: ran {len(todo)} jobs in {wall:.1f} s ({counts['ok']} ok, {counts['error']} errors)")
        result = {"total": len(jobs), "skipped": skipped, "ran": len(todo), "ok": counts["ok"], "errors": counts["error"],
                  "wall_s": wall, "backend": backend}
        if summary:
            result["summary"] = write_summary(cfg, out, log=log)
        return result


# -- summary -------------------------------------------------------------------------------------
def _axes(cfg: SweepConfig) -> tuple[str | None, str | None]:
    names = cfg.parameter_names()
    x = cfg.summary.x or (names[0] if names else None)
    y = cfg.summary.y or next((n for n in names if n != x), None)
    return x, y


def _key(v: Any) -> Any:
    return (0, float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, str(v))


def aggregate(cfg: SweepConfig, rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per (panel, x, y) cell: replicates averaged, a 95 % interval of the mean.

    Panels are the variant labels combined with every swept parameter other than x and y.
    P0: the Wilson interval of the pooled runs (sum of survivals / sum of runs); P1 - P3: a normal
    interval over the replicates (a single replicate: no spread, the interval is the value).
    """
    from swarm_env.sim.stats import mean_interval, wilson_interval

    x, y = _axes(cfg)
    others = [n for n in cfg.parameter_names() if n not in (x, y)]
    cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    errors: dict[tuple, int] = defaultdict(int)
    for r in rows:
        panel = r["label"] + "".join(f", {n}={r.get(n)}" for n in others if r.get(n) is not None)
        key = (panel, r.get(x) if x else None, r.get(y) if y else None)
        if r["status"] == "ok" and isinstance(r.get("hvu_survival"), (int, float)):
            cells[key].append(r)
        else:
            errors[key] += 1
    out = []
    order = {s.display: i for i, s in enumerate(cfg.job_specs())}

    def rank(k: tuple) -> tuple:
        label = next((lb for lb in order if k[0] == lb or k[0].startswith(lb + ", ")), k[0])
        return (order.get(label, len(order)), k[0], _key(k[1]), _key(k[2]))

    for key in sorted(set(cells) | set(errors), key=rank):
        rs = cells.get(key, [])
        entry = {"panel": key[0], "x": key[1], "y": key[2], "n_jobs": len(rs), "n_errors": errors.get(key, 0),
                 "mean": None, "lo": None, "hi": None, "half_width": None, "mode": rs[0]["mode"] if rs else None}
        if rs:
            vals = [float(r["hvu_survival"]) for r in rs]
            if rs[0]["mode"] == "P0":
                k = sum(v * int(r["runs"]) for v, r in zip(vals, rs))
                n = sum(int(r["runs"]) for r in rs)
                mean, (lo, hi) = k / n, wilson_interval(k, n)
            elif len(rs) == 1:
                mean, lo, hi = vals[0], float(rs[0]["hvu_lo"]), float(rs[0]["hvu_hi"])
            else:
                import numpy as np

                mean, lo, hi = mean_interval(np.asarray(vals))
            entry.update(mean=mean, lo=lo, hi=hi, half_width=(hi - lo) / 2)
        out.append(entry)
    return out


def summary_markdown(cfg: SweepConfig, cells: list[dict[str, Any]]) -> str:
    x, y = _axes(cfg)
    head = f"| panel | {x or '-'} | {y or '-'} | HVU survival at t_f (95 % CI) | jobs | errors |\n|---|---|---|---|---|---|\n"
    body = ""
    for c in cells:
        v = "n/a" if c["mean"] is None else f"{c['mean']:.3f} [{c['lo']:.3f}, {c['hi']:.3f}]"
        body += f"| {c['panel']} | {c['x']} | {c['y']} | {v} | {c['n_jobs']} | {c['n_errors']} |\n"
    return f"{cfg.name}: P0 HVU survival by {x} and {y} ({cfg.replicates} replicate(s) per cell)\n\n" + head + body


def plot_heatmap(cfg: SweepConfig, cells: list[dict[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Heatmaps of HVU survival over (x, y), one panel each; cells show the mean and its 95 % interval
    [lo, hi] (asymmetric, as in summary.md: Wilson in P0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x, y = _axes(cfg)
    panels = list(dict.fromkeys(c["panel"] for c in cells)) or ["(no results)"]
    xs = sorted({c["x"] for c in cells}, key=_key) or [None]
    ys = sorted({c["y"] for c in cells}, key=_key) or [None]
    n = len(panels)
    fig, axs = plt.subplots(1, n, figsize=(1.2 + 1.1 * len(xs) * n + 0.6 * n, 1.4 + 0.8 * len(ys)), squeeze=False,
                            constrained_layout=True)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#d0d0d0")
    im = None
    for ax, panel in zip(axs[0], panels):
        grid = np.full((len(ys), len(xs)), np.nan)
        text = [["n/a"] * len(xs) for _ in ys]
        for c in cells:
            if c["panel"] != panel:
                continue
            i, j = ys.index(c["y"]), xs.index(c["x"])
            if c["mean"] is not None:
                grid[i, j] = c["mean"]
                text[i][j] = f"{c['mean']:.2f}\n[{c['lo']:.2f}, {c['hi']:.2f}]"
            elif c["n_errors"]:
                text[i][j] = "error"
        im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
        for i in range(len(ys)):
            for j in range(len(xs)):
                v = grid[i, j]
                ax.text(j, i, text[i][j], ha="center", va="center", fontsize=8,
                        color="black" if (np.isnan(v) or v > 0.55) else "white")
        ax.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, (int, float)) else str(v) for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, (int, float)) else str(v) for v in ys])
        ax.set_xlabel(_pretty(x))
        ax.set_ylabel(_pretty(y))
        ax.set_title(panel, fontsize=9)
    if im is not None:
        fig.colorbar(im, ax=axs[0].tolist(), shrink=0.9, label="P0 HVU survival at $t_f$")
    fig.suptitle(title or cfg.summary.title or cfg.name, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _pretty(name: str | None) -> str:
    return {"sigma_ratio": "$\\sigma_d / \\sigma_a$", "lambda_ratio": "$\\lambda_d / \\lambda_a$",
            None: ""}.get(name, str(name))


def write_summary(cfg: SweepConfig, out: str | Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Aggregate ``OUT/results.csv`` into ``summary.csv``, ``summary.md`` and the heatmap ``summary.png``."""
    from .runs import atomic_write_text

    out = Path(out)
    rows = read_results(out / "results.csv")
    cells = aggregate(cfg, rows)
    buf = io.StringIO()
    cols = ["panel", "x", "y", "mean", "lo", "hi", "half_width", "n_jobs", "n_errors", "mode"]
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for c in cells:
        w.writerow({k: _cell(c[k]) for k in cols})
    atomic_write_text(out / "summary.csv", buf.getvalue())
    md = summary_markdown(cfg, cells)
    atomic_write_text(out / "summary.md", md)
    jobs = [r for r in rows if r["status"] == "ok"]
    first = jobs[0] if jobs else {}
    sc = cfg.base.scenario if not cfg.variants else ", ".join(dict.fromkeys(s.scenario for s in cfg.job_specs()))
    title = cfg.summary.title or (f"{cfg.name}: {sc}, {first.get('mode', 'P0')} HVU survival over "
                                  f"{first.get('runs', '?')} runs x {cfg.replicates} replicate(s); [95 % interval]")
    plot_heatmap(cfg, cells, out / "summary.png", title=title)
    log("\n" + md)
    return {"cells": cells, "markdown": md}
