"""The benchmark (``swarm benchmark``): every controller family on task distributions, held-out draws.

A suite (``configs/suites/NAME.yaml``) lists tasks (:mod:`swarm_env.sim.tasks`: distributions over
engagements), controllers, the held-out draws to evaluate on and the P0 runs per draw::

    name: paper
    runs: 20               # P0 realisations per draw
    draws: 4               # held-out draws 0..3 of every task (or name them: --param-seeds/--layout-seeds)
    seed: 0                # seed of the P0 draws (the same for every controller: paired)
    tasks: [ {name: ..., scenario: ..., attackers: [90, 110], ...}, ... ]
    controllers:
      - {label: stationary, spec: stationary}
      - {label: greedy, spec: greedy}
      - {label: "open-loop Bernstein (P2)", open_loop: {mode: P2, iters: 10, order: 7}}
      - {label: MPC, spec: "mpc?replan_every=10", tasks: [small]}     # only on some tasks
      - {label: my policy, spec: runs/ppo_task_small, family: learned}  # a run folder (hook)

Every (task, controller, draw) result is written to ``OUT/results/TASK/CONTROLLER/DRAW.json`` as it
completes (the draw, the summary, the per-run samples and the compute); running the command
again on the same folder skips what is there (resumable), and refuses a result whose draw or
controller differs from the suite's. The leaderboard pools each row's draws x runs:

* HVU survival by both estimators (:mod:`swarm_env.sim.stats`): Bernoulli and
  Rao-Blackwellised, each with a layout-level (cluster, Student t over the draws) interval, and
  the ratio of their interval widths on the same runs;
* attackers destroyed, defenders lost (cluster intervals);
* the paired difference of the row's per-run RB survivals to the best open-loop row's (the same
  draws and P0 random numbers), clustered by draw;
* compute: build once (s), build per draw (s, e.g. a per-draw plan), online per engagement (s).

It is written as ``leaderboard.md``, ``leaderboard.json`` and ``leaderboard.png``. Families:
``open_loop`` (stationary, per-draw Bernstein plans), ``closed_loop`` (greedy, screen, MPC) and
``learned`` (run folders: trained on the task's *training* draws only; this module trains
nothing itself and records what it was given).

``calibrate`` (``swarm benchmark --calibrate``) scans one scenario field of one task on its
*training* draws with one controller, and reports the HVU survival per value, so a task's
parameter can be set to put the strongest open-loop row inside [0.2, 0.8] before the held-out
evaluation (docs/benchmarks.md, "Calibration").
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from swarm_env.sim.tasks import Task, TaskDraw, draw_seeds

from .config import ConfigError, format_validation_error, read_config
from .runs import atomic_write_text, make_run_dir, write_json
from .task_draws import (
    OPEN_LOOP_OPTIONS as _OPEN_LOOP_OPTIONS,
)
from .task_draws import (
    REPLAN_OPTIONS as _REPLAN_OPTIONS,
)
from .task_draws import (
    TaskDraws,
    draw_plan_points,
    draw_plan_tracker,
    replan_from_points,
)

__all__ = ["HEADLINE_END", "HEADLINE_START", "SuiteConfig", "build_open_loop_plan", "calibrate", "draw_plan_points",
           "draw_plan_tracker", "ensure_trained", "headline_markdown", "leaderboard", "load_suite", "publish_headline",
           "replan_from_points", "run_benchmark", "train_folder"]

FAMILIES = ("open_loop", "closed_loop", "learned")


class BenchController(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    label: str
    spec: str | None = None
    open_loop: dict[str, Any] | None = None
    # with open_loop: receding-horizon re-planning (agents.mpc.RecedingHorizonController keywords:
    # replan_every, iters, window, ...) from the draw's open-loop plan: closed loop with the plan as its start
    replan: dict[str, Any] | None = None
    # a training config (name in configs/train/ or a path) of a policy trained on the task's training draws
    # (dagger.task: SUITE:TASK), or one per task ({TASK: CONFIG}; the row runs on those tasks): trained once
    # into OUT/train/TASK/LABEL (resumed if killed), then evaluated on the held-out draws
    train: str | dict[str, str] | None = None
    family: Literal["open_loop", "closed_loop", "learned"] | None = None
    tasks: list[str] | None = None  # only these tasks (None: all)

    @model_validator(mode="after")
    def _one(self) -> BenchController:
        if sum(x is not None for x in (self.spec, self.open_loop, self.train)) != 1:
            raise ValueError(f"controller {self.label!r}: give exactly one of spec, open_loop, train")
        if self.train is not None and self.replan is not None:
            raise ValueError(f"controller {self.label!r}: replan goes with open_loop, not with train")
        if self.open_loop is not None and set(self.open_loop) - _OPEN_LOOP_OPTIONS:
            raise ValueError(f"controller {self.label!r}: open_loop takes {sorted(_OPEN_LOOP_OPTIONS)}, "
                             f"got {sorted(set(self.open_loop) - _OPEN_LOOP_OPTIONS)}")
        if self.replan is not None and self.open_loop is None:
            raise ValueError(f"controller {self.label!r}: replan re-plans from the per-draw plan: give open_loop too")
        if self.replan is not None and set(self.replan) - _REPLAN_OPTIONS:
            raise ValueError(f"controller {self.label!r}: replan takes {sorted(_REPLAN_OPTIONS)}, "
                             f"got {sorted(set(self.replan) - _REPLAN_OPTIONS)}")
        return self

    def train_config(self, task: str) -> str | None:
        """The training config of this row on ``task`` (None: not a trained row, or not on that task)."""
        if isinstance(self.train, dict):
            return self.train.get(task)
        return self.train

    def runs_on(self, task: str) -> bool:
        if self.tasks is not None and task not in self.tasks:
            return False
        return not isinstance(self.train, dict) or task in self.train

    @property
    def kind(self) -> str:
        if self.family is not None:
            return self.family
        if self.train is not None:
            return "learned"
        if self.replan is not None:
            return "closed_loop"
        if self.open_loop is not None or self.spec == "stationary":
            return "open_loop"
        if self.spec in ("greedy", "screen") or (self.spec or "").split("?")[0].split(":")[0] in ("mpc", "plan"):
            return "closed_loop"
        return "learned"


class SuiteConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "suite"
    runs: int = Field(20, ge=1, le=100_000)
    draws: int = Field(4, ge=1, le=10_000)
    draw_offset: int = Field(0, ge=0)
    # more (or fewer) held-out draws for some tasks: {TASK: n} (a cheap task can afford the draws that make
    # its paired intervals tight)
    task_draws: dict[str, Annotated[int, Field(ge=1, le=10_000)]] = {}
    seed: int = Field(0, ge=0)
    dtype: Literal["float32", "float64"] = "float32"
    tasks: list[dict[str, Any]]
    controllers: list[BenchController]
    note: str = ""

    @model_validator(mode="after")
    def _check(self) -> SuiteConfig:
        names = [t.get("name") for t in self.tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"tasks: names must be unique, got {names}")
        labels = [c.label for c in self.controllers]
        if len(set(labels)) != len(labels):
            raise ValueError(f"controllers: labels must be unique, got {labels}")
        for t in self.task_draws:
            if t not in names:
                raise ValueError(f"task_draws names {t!r}, not a task of the suite ({names})")
        for c in self.controllers:
            for t in [*(c.tasks or []), *(c.train if isinstance(c.train, dict) else [])]:
                if t not in names:
                    raise ValueError(f"controller {c.label!r}: tasks names {t!r}, not a task of the suite ({names})")
        return self

    def task_objects(self) -> list[Task]:
        return [Task(t, suite=self.name) for t in self.tasks]


def load_suite(spec: Any, overrides: list[str] | None = None) -> SuiteConfig:
    """A suite by name (``configs/suites/NAME.yaml``), path or dict, with ``--set`` overrides."""
    data, source = read_config(spec, "suites", "suite", overrides)
    try:
        cfg = SuiteConfig(**data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, "suite", source, SuiteConfig, overrides)) from None
    cfg.task_objects()  # every task checked before anything runs (TaskError names the field)
    return cfg


def _slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")


# -- controllers per draw ---------------------------------------------------------------------------
def build_open_loop_plan(draw: TaskDraw, runs: int, options: dict[str, Any], dtype,
                         replan: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """The per-draw open-loop plan (:func:`draw_plan_points`) as the controller of ``runs`` P0 runs,
    and its build info. With ``replan`` (keywords of :class:`agents.mpc.RecedingHorizonController`)
    the controller re-plans from that plan in the same mode (MPC started from the open-loop plan:
    the same plan until the first re-plan, so its row against the plan's is the value of feedback)."""
    import numpy as np
    import torch

    from agents.bernstein import basis
    from agents.trajectory import TrajectoryController

    t0 = time.perf_counter()
    cp, info = draw_plan_points(draw, options)
    if replan is not None:
        ctrl = replan_from_points(cp, draw, info, replan)
        return ctrl, {**info, "per_draw_build_s": time.perf_counter() - t0, "replan": dict(replan)}
    sc = draw.scenario
    t = np.arange(sc.n_steps + 1) * sc.dt / sc.t_final
    grid = np.einsum("tj,lmjc->tlmc", basis(cp.shape[2] - 1, np.clip(t, 0, 1)), cp)
    grid = np.repeat(grid, runs, axis=1)
    ctrl = TrajectoryController(torch.as_tensor(grid, dtype=dtype))
    return ctrl, {**info, "per_draw_build_s": time.perf_counter() - t0}


def train_folder(out: Path, task: str, label: str) -> Path:
    """Where the benchmark trains a ``train:`` controller of ``task``: ``OUT/train/TASK/LABEL``."""
    return Path(out) / "train" / _slug(task) / _slug(label)


def ensure_trained(entry: BenchController, task: Task, suite: SuiteConfig, out: Path, log=print) -> Path:
    """Train ``entry.train`` for ``task`` unless its folder holds a finished run (a killed one is resumed);
    the config must train on this very task (``dagger.task: SUITE:TASK`` with the suite's definition of it)."""
    from .config import load_train_config

    cfg = load_train_config(entry.train_config(task.name))
    want = f"{suite.name}:{task.name}"
    got = cfg.dagger.task if cfg.dagger is not None else None
    if got != want:
        raise ConfigError(f"controller {entry.label!r}: train: {entry.train_config(task.name)!r} trains on {got or 'no task'} (dagger.task), "
                          f"not on this suite's task {want!r}: set its dagger.task to {want} or limit the controller "
                          "with tasks: [...]")
    theirs = TaskDraws(got, cfg).task.data
    if theirs != task.data:
        raise ConfigError(f"controller {entry.label!r}: the trainer reads task {want!r} from configs/suites/{suite.name}.yaml, "
                          "which differs from the suite given here; train on the same definition (name the suite, or "
                          "save it under configs/suites/)")
    folder = train_folder(out, task.name, entry.label)
    if (folder / "results.json").exists():
        return folder
    from .trainers import train

    resume = (folder / "config.yaml").exists()
    log(f"  {task.name:<14} {entry.label:<26} training {entry.train_config(task.name)} into {folder}{' (resumed)' if resume else ''}")
    if resume:  # its own saved config (the checkpoints belong to it)
        import yaml

        cfg = load_train_config(yaml.safe_load((folder / "config.yaml").read_text())["train"])
    train(cfg, folder, resume=resume, progress=False)
    return folder


def _training_wall(folder: Path) -> float | None:
    try:
        return float(json.loads((folder / "results.json").read_text())["wall_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _controller(entry: BenchController, draw: TaskDraw, runs: int, dtype, cache: dict[str, Any],
                out: Path | None = None) -> tuple[Any, dict]:
    if entry.open_loop is not None:
        return build_open_loop_plan(draw, runs, entry.open_loop, dtype, entry.replan)
    from agents import resolve_controller

    if entry.spec == "stationary":
        return None, {}
    spec = entry.spec if entry.train is None else str(train_folder(out or Path("."), draw.task, entry.label))
    t0 = time.perf_counter()
    ctrl = resolve_controller(spec, draw.scenario)
    build = time.perf_counter() - t0
    if entry.kind == "learned":  # built once (trained / loaded), reused on every draw
        folder = Path(spec)
        trained = _training_wall(folder if folder.is_dir() else folder.parent)
        cache.setdefault(entry.label, trained if trained is not None else build)
    if getattr(ctrl, "draw_plan", None) is not None:  # a residual on the draw's own plan: build it (per draw)
        tracker, info = draw_plan_tracker(draw, ctrl.draw_plan)
        ctrl.set_base(tracker)
        return ctrl, info
    return ctrl, {}


def _result_path(out: Path, task: str, label: str, draw: TaskDraw) -> Path:
    return out / "results" / _slug(task) / _slug(label) / f"{draw.label}.json"


def _controller_ident(controller: dict[str, Any]) -> dict[str, Any]:
    """A controller's part of a result's identity: without ``replan`` / ``train`` when it has none (results
    saved before the fields existed, and those saved with ``null``, name the same controller)."""
    return {k: v for k, v in controller.items() if not (k in ("replan", "train") and v is None)}


def run_cell(entry: BenchController, draw: TaskDraw, cfg: SuiteConfig, out: Path, log=print) -> dict[str, Any]:
    """One (task, controller, draw): evaluate (or reuse the saved result) and save it."""
    import numpy as np
    import torch

    from .evaluation import evaluate_controller, summary

    path = _result_path(out, draw.task, entry.label, draw)
    ident = {"draw": draw.to_dict(), "scenario": draw.scenario.to_dict(), "controller": _controller_ident(entry.model_dump()),
             "runs": cfg.runs, "seed": cfg.seed, "dtype": cfg.dtype}
    if entry.train is not None:  # the policy trained: a retrained folder is another controller
        import hashlib

        policy = train_folder(out, draw.task, entry.label) / "best_policy.pt"
        if not policy.is_file():
            raise ConfigError(f"controller {entry.label!r}: {policy} is missing: run swarm benchmark without --only-saved "
                              "to train it")
        ident["policy_sha256"] = hashlib.sha256(policy.read_bytes()).hexdigest()
    if path.exists():
        saved = json.loads(path.read_text())
        if isinstance(saved.get("ident"), dict) and isinstance(saved["ident"].get("controller"), dict):
            saved["ident"]["controller"] = _controller_ident(saved["ident"]["controller"])
        if saved.get("ident") != json.loads(json.dumps(ident)):
            raise ConfigError(f"{path} holds a result for another draw or controller setting than the suite's: delete it "
                              "or use another --out")
        return saved
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    cache: dict[str, Any] = {}
    ctrl, info = _controller(entry, draw, cfg.runs, dtype, cache, out)
    att, dfd = draw.layout(dtype)
    res = evaluate_controller(ctrl, draw.scenario, mode="P0", runs=cfg.runs, seed=cfg.seed, layout_seed=None,
                              dtype=dtype, attacker_pos=att, defender_pos=dfd)
    cost = res.get("controller_cost", {}) or {}
    s = summary(res, curves=False)
    per_run = {k: np.asarray(v, dtype=float).tolist() for k, v in res["per_run"].items()}
    rec = {"ident": ident, "summary": s, "per_run": per_run, "wall_s": res["wall_s"],
           "compute": {"build_once_s": cache.get(entry.label, 0.0), "per_draw_build_s": info.get("per_draw_build_s", 0.0),
                       "online_s_per_engagement": float(cost.get("replan_s_per_engagement", 0.0) or 0.0)},
           "build_info": {k: v for k, v in info.items() if k != "per_draw_build_s"}}
    write_json(path, rec)
    h, r = s["hvu_survival"], s["hvu_survival_rb"]
    plan = f", {info['per_draw_build_s']:.1f} s plan" if "per_draw_build_s" in info else ""
    log(f"  {draw.task:<14} {entry.label:<26} {draw.label:<18} HVU {h['mean']:.3f}  RB {r['mean']:.3f}  "
        f"({res['wall_s']:.1f} s eval{plan})")
    return json.loads(json.dumps(rec))


# -- the leaderboard ---------------------------------------------------------------------------------
def _row(task: Task, entry: BenchController, recs: list[dict[str, Any]]) -> dict[str, Any]:
    import numpy as np

    from swarm_env.sim.stats import cluster_interval, estimator_summary

    alive = np.concatenate([r["per_run"]["hvu_alive"] for r in recs])
    rb = np.concatenate([r["per_run"]["hvu_rb"] for r in recs])
    att = np.concatenate([r["per_run"]["attackers_destroyed"] for r in recs])
    dfd = np.concatenate([r["per_run"]["defenders_lost"] for r in recs])
    clusters = np.concatenate([np.full(len(r["per_run"]["hvu_rb"]), i) for i, r in enumerate(recs)])
    est = estimator_summary(alive, rb, clusters)

    def clip(d: dict[str, float], hi: float | None = None) -> dict[str, float]:
        # a probability (a count) stays in [0, 1] (>= 0): the t interval over few draws can pass its bounds
        return {**d, "lo": max(0.0, d["lo"]), "hi": d["hi"] if hi is None else min(hi, d["hi"])}

    est["bernoulli_layouts"], est["rao_blackwell_layouts"] = clip(est["bernoulli_layouts"], 1.0), clip(
        est["rao_blackwell_layouts"], 1.0)
    n_att = [r["ident"]["scenario"]["n_attackers"] for r in recs]
    n_def = [r["ident"]["scenario"]["n_defenders"] for r in recs]
    comp = [r["compute"] for r in recs]
    return {
        "task": task.name, "label": entry.label, "family": entry.kind, "draws": [r["ident"]["draw"]["label"] for r in recs],
        "runs": int(alive.size), "runs_per_draw": int(recs[0]["ident"]["runs"]),
        "hvu_survival": est["bernoulli_layouts"], "hvu_survival_rb": est["rao_blackwell_layouts"],
        "hvu_survival_runs": est["bernoulli"], "hvu_survival_rb_runs": est["rao_blackwell"],
        "variance": est["variance"], "width_ratio": est["width_ratio"],
        "attackers_destroyed": clip(cluster_interval(att, clusters)), "defenders_lost": clip(cluster_interval(dfd, clusters)),
        "n_attackers_mean": float(np.mean(n_att)), "n_defenders_mean": float(np.mean(n_def)),
        "build_once_s": float(max(c["build_once_s"] for c in comp)),
        "per_draw_build_s": float(np.mean([c["per_draw_build_s"] for c in comp])),
        "online_s_per_engagement": float(np.mean([c["online_s_per_engagement"] for c in comp])),
        "eval_wall_s": float(sum(r["wall_s"] for r in recs)),
        "_rb": rb, "_clusters": clusters,
    }


def leaderboard(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Add, per task, the paired difference of every row to the best open-loop row (RB per run,
    clustered by draw); drop the samples. Rows of one task must share the draws."""
    import numpy as np

    from swarm_env.sim.stats import paired_difference

    out = []
    for task in dict.fromkeys(r["task"] for r in rows):
        group = [r for r in rows if r["task"] == task]
        opens = [r for r in group if r["family"] == "open_loop"]
        best = max(opens, key=lambda r: r["hvu_survival_rb"]["mean"]) if opens else None
        for r in group:
            r = dict(r)
            if best is not None and r["draws"] == best["draws"]:
                d = paired_difference(r["_rb"], best["_rb"], r["_clusters"])  # a difference of probabilities: in [-1, 1]
                r["paired_difference_to_best_open_loop"] = {**d, "lo": max(-1.0, d["lo"]), "hi": min(1.0, d["hi"])}
                r["best_open_loop"] = best["label"]
            r["non_saturated"] = bool(best is not None and 0.2 <= best["hvu_survival_rb"]["mean"] <= 0.8)
            out.append({k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items() if not k.startswith("_")})
    return out


def leaderboard_markdown(rows: list[dict[str, Any]], cfg: SuiteConfig, tasks: list[Task]) -> str:
    def iv(d: dict[str, float], fmt: str = ".3f") -> str:
        return f"{d['mean']:{fmt}} [{d['lo']:{fmt}}, {d['hi']:{fmt}}]"

    def secs(v: float) -> str:
        return "-" if not v or v < 0.01 else (f"{v:.0f}" if v >= 10 else f"{v:.2g}")

    lines = [f"Suite `{cfg.name}`: P0, {cfg.runs} runs per draw, seed {cfg.seed}; intervals 95 %, over the draws "
             "(Student t; draws are the random effect). RB: Rao-Blackwellised HVU survival; Bernoulli: fraction of runs "
             "the HVU lives. Paired difference: RB per run minus the best open-loop row's, same draws and P0 numbers.", ""]
    by_task = {t.name: t for t in tasks}
    for task in dict.fromkeys(r["task"] for r in rows):
        group = [r for r in rows if r["task"] == task]
        t = by_task.get(task)
        desc = t.describe() if t else {}
        bodies = desc.get("bodies", ["?", "?"])
        lines.append(f"### {task} ({bodies[0]}-{bodies[1]} bodies, {len(group[0]['draws'])} held-out draws)")
        lines.append("")
        lines.append("| controller | family | HVU survival, RB | HVU survival, Bernoulli | RB/Bernoulli width | "
                     "paired diff. to best open loop | attackers destroyed | defenders lost | build once (s) | "
                     "build per draw (s) | online per engagement (s) |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in sorted(group, key=lambda r: -r["hvu_survival_rb"]["mean"]):
            d = r.get("paired_difference_to_best_open_loop")
            diff = "-" if d is None else ("reference" if r["label"] == r["best_open_loop"] else iv(d, "+.3f"))
            wr = "-" if r["width_ratio"] is None else f"{r['width_ratio']:.2f}"
            lines.append(f"| {r['label']} | {r['family']} | {iv(r['hvu_survival_rb'])} | {iv(r['hvu_survival'])} | {wr} | "
                         f"{diff} | {iv(r['attackers_destroyed'], '.1f')} | {iv(r['defenders_lost'], '.1f')} | "
                         f"{secs(r['build_once_s'])} | {secs(r['per_draw_build_s'])} | {secs(r['online_s_per_engagement'])} |")
        sat = group[0]["non_saturated"]
        lines.append("")
        lines.append(f"Best open-loop row in [0.2, 0.8]: {'yes' if sat else 'no'}.")
        lines.append("")
    return "\n".join(lines)


# -- the README's headline: generated from a saved leaderboard, never copied by hand ----------------------
HEADLINE_START = "<!-- headline-comparison:start"
HEADLINE_END = "<!-- headline-comparison:end -->"
_FAMILY_ORDER = {"closed_loop": 0, "learned": 1, "open_loop": 2}


def headline_markdown(board: dict[str, Any], source: str, command: str) -> str:
    """The headline table of a leaderboard (``board``: the content of a ``leaderboard.json``): one row
    per controller, one column per task with its RB HVU survival [95 % interval over the draws] and
    the paired difference to the task's best open-loop row; ``source`` (the JSON's path) and
    ``command`` (what produced it) are named above the table. Pure: the same board gives the same text
    (the test of the README re-renders it from ``source``)."""
    rows = board["rows"]
    suite = board["suite"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cells = {(r["label"], r["task"]): r for r in rows}
    fam = {r["label"]: r["family"] for r in rows}
    labels = sorted(dict.fromkeys(r["label"] for r in rows), key=lambda lb: (_FAMILY_ORDER.get(fam[lb], 9), lb))

    def iv(d: dict[str, float], fmt: str = ".3f") -> str:
        return f"{d['mean']:{fmt}} [{d['lo']:{fmt}}, {d['hi']:{fmt}}]"

    head = []
    for t in tasks:
        first = next(r for r in rows if r["task"] == t)
        head.append(f"{t} ({len(first['draws'])} draws)")
    lines = [f"Suite `{suite['name']}`, P0 HVU survival on **held-out draws** (Rao-Blackwellised, 95 % interval over "
             f"the draws; {suite['runs']} runs per draw, seed {suite['seed']}); below it in each cell, the paired "
             "difference to the task's best open-loop row (same draws and P0 numbers). Generated from "
             f"[`{source}`]({source}) by `{command}`; do not edit by hand. Tasks, controllers, compute and "
             "the calibration: [docs/leaderboard.md](docs/leaderboard.md).", "",
             "| controller | family | " + " | ".join(head) + " |",
             "|---|---|" + "---|" * len(tasks)]
    for lb in labels:
        out = []
        for t in tasks:
            r = cells.get((lb, t))
            if r is None:
                out.append("not run")
                continue
            d = r.get("paired_difference_to_best_open_loop")
            diff = "" if d is None else ("<br>best open loop" if r["label"] == r.get("best_open_loop")
                                         else f"<br>{iv(d, '+.3f')}")
            out.append(iv(r["hvu_survival_rb"]) + diff)
        lines.append(f"| {lb} | {fam[lb].replace('_', ' ')} | " + " | ".join(out) + " |")
    sat = []
    for t in tasks:
        r = next(r for r in rows if r["task"] == t)
        sat.append(f"{t} {'yes' if r['non_saturated'] else 'no'}")
    lines += ["", "Best open-loop row inside [0.2, 0.8] (not saturated): " + ", ".join(sat) + "."]
    if board.get("not_run"):
        lines += ["", "Not run: " + "; ".join(board["not_run"]) + "."]
    return "\n".join(lines) + "\n"


def publish_headline(readme: str | Path, board_json: str | Path, command: str) -> None:
    """Replace the section of ``readme`` between the headline markers (:data:`HEADLINE_START` ...,
    :data:`HEADLINE_END`) by :func:`headline_markdown` of ``board_json`` (a path relative to the
    README's folder, written into the start marker so that the README names its own source)."""
    readme = Path(readme)
    text = readme.read_text()
    start, end = text.find(HEADLINE_START), text.find(HEADLINE_END)
    if start < 0 or end < start:
        raise ValueError(f"{readme}: no headline section (a line starting {HEADLINE_START!r} and a later "
                         f"{HEADLINE_END!r}); add the two markers where the table goes")
    source = Path(board_json)
    rel = source.resolve().relative_to(readme.resolve().parent).as_posix()
    board = json.loads(source.read_text())
    body = (f"{HEADLINE_START} source={rel} (generated: `swarm benchmark ... --headline README.md`) -->\n"
            "## Headline comparison\n\n" + headline_markdown(board, rel, command))
    atomic_write_text(readme, text[:start] + body + text[end:])


def headline_source(readme_text: str) -> str | None:
    """The leaderboard JSON a README's headline section names (``source=PATH`` in its start marker)."""
    m = re.search(re.escape(HEADLINE_START) + r" source=(\S+)", readme_text)
    return m.group(1) if m else None


def plot_leaderboard(rows: list[dict[str, Any]], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks), 0.42 * max(
        len([r for r in rows if r["task"] == t]) for t in tasks) + 2.2), squeeze=False)
    colours = {"open_loop": "#4C72B0", "closed_loop": "#DD8452", "learned": "#55A868"}
    for ax, task in zip(axes[0], tasks):
        group = sorted([r for r in rows if r["task"] == task], key=lambda r: r["hvu_survival_rb"]["mean"])
        y = np.arange(len(group))
        for key, dy, alpha, hatch in (("hvu_survival_rb", -0.18, 0.9, ""), ("hvu_survival", 0.18, 0.45, "//")):
            m = np.array([r[key]["mean"] for r in group])
            lo = np.array([r[key]["lo"] for r in group])
            hi = np.array([r[key]["hi"] for r in group])
            ax.barh(y + dy, m, height=0.36, xerr=np.clip(np.stack([m - lo, hi - m]), 0, None), capsize=2,
                    color=[colours[r["family"]] for r in group], alpha=alpha, hatch=hatch, edgecolor="0.3", lw=0.5)
            ax.plot(m, y + dy, "|", color="0.15", ms=7)  # the mean, visible at 0 too
        ax.axvspan(0.2, 0.8, color="0.9", zorder=-1)
        ax.set_yticks(y, [r["label"] for r in group], fontsize=8)
        ax.set_xlim(0, 1.05)
        ax.set_xlabel("HVU survival at t_f (solid: RB, hatched: Bernoulli)", fontsize=8)
        ax.set_title(task, fontsize=10)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours.values()]
    fig.legend(handles, list(colours), loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_benchmark(cfg: SuiteConfig, out: str | Path, *, tasks: list[str] | None = None,
                  controllers: list[str] | None = None, param_seeds: list[int] | None = None,
                  layout_seeds: list[int] | None = None, only_saved: bool = False, log=print) -> dict[str, Any]:
    """Evaluate every (task, controller, draw) not yet in ``out`` and write the leaderboard
    (``only_saved``: evaluate nothing, the leaderboard of the saved cells; a row with a missing
    draw is left out and listed under "not run")."""
    import os

    out = Path(out)
    all_tasks = cfg.task_objects()
    names = [t.name for t in all_tasks]
    for t in tasks or []:
        if t not in names:
            raise ConfigError(f"--tasks: {t!r} is not a task of suite {cfg.name!r} ({names})")
    labels = [c.label for c in cfg.controllers]
    for c in controllers or []:
        if c not in labels:
            raise ConfigError(f"--controllers: {c!r} is not a controller of suite {cfg.name!r} ({labels})")
    chosen = [t for t in all_tasks if not tasks or t.name in tasks]
    entries = [c for c in cfg.controllers if not controllers or c.label in controllers]
    if not only_saved:
        make_run_dir(out, {"benchmark": cfg.model_dump(), "tasks": [t.describe() for t in chosen],
                           "param_seeds": param_seeds, "layout_seeds": layout_seeds}, seed=cfg.seed)
    t_start = time.perf_counter()
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    rows: list[dict[str, Any]] = []
    missing: list[str] = []
    for task in chosen:
        if param_seeds or layout_seeds:
            default = draw_seeds(cfg.task_draws.get(task.name, cfg.draws), cfg.draw_offset)
            draws = task.draws(param_seeds or default, layout_seeds or default)
        else:
            draws = task.heldout_draws(cfg.task_draws.get(task.name, cfg.draws), cfg.draw_offset)
        if not all(d.heldout for d in draws):
            log(f"  note: {task.name}: some named draws are training draws (seeds below the held-out range)")
        for entry in entries:
            if not entry.runs_on(task.name):
                continue
            if only_saved:
                gone = [d.label for d in draws if not _result_path(out, task.name, entry.label, d).exists()]
                if gone:
                    missing.append(f"{task.name} / {entry.label}: draws {', '.join(gone)} not evaluated")
                    continue
            if entry.train is not None and not only_saved:
                ensure_trained(entry, task, cfg, out, log)
            recs = [run_cell(entry, d, cfg, out, log) for d in draws]
            rows.append(_row(task, entry, recs))
    board = leaderboard(rows)
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    md = leaderboard_markdown(board, cfg, chosen)
    if missing:
        md += "\nNot run (no saved result):\n\n" + "".join(f"- {m}\n" for m in missing)
    md += f"\nWall time of this invocation {wall:.0f} s (cells already saved are reused); load average {load0} -> {load1}.\n"
    atomic_write_text(out / "leaderboard.md", md)
    write_json(out / "leaderboard.json", {"suite": cfg.model_dump(), "rows": board, "wall_s": wall, "not_run": missing,
                                          "load_average": [load0, load1]})
    if board:
        plot_leaderboard(board, out / "leaderboard.png", title=f"suite {cfg.name}: P0 HVU survival on held-out draws")
    log("\n" + md)
    return {"rows": board, "markdown": md, "wall_s": wall}


# -- calibration ------------------------------------------------------------------------------------
def calibrate(cfg: SuiteConfig, task_name: str, field: str, values: list[float], controller: str, draws: int,
              out: str | Path | None = None, log=print) -> dict[str, Any]:
    """HVU survival (RB, pooled over ``draws`` training draws) of ``controller`` on task ``task_name``
    with the scenario field ``field`` fixed at each of ``values`` (training draws only: calibrating
    on the held-out draws would fit the task to them)."""
    import numpy as np

    from swarm_env.sim.tasks import training_only

    base = {t["name"]: t for t in cfg.tasks}
    if task_name not in base:
        raise ConfigError(f"--calibrate: {task_name!r} is not a task of suite {cfg.name!r} ({sorted(base)})")
    entry = {c.label: c for c in cfg.controllers}.get(controller)
    if entry is None:
        raise ConfigError(f"--calibrate-controller: {controller!r} is not a controller of suite {cfg.name!r}")
    out = Path(out) if out is not None else None
    table = []
    for v in values:
        data = dict(base[task_name])
        if field in ("attackers", "defenders", "distance", "spread", "defender_radius", "defender_cap_angle"):
            data[field] = v
        else:
            data["params"] = {**dict(data.get("params") or {}), field: v}
        task = Task(data, suite=cfg.name)
        ds = training_only(task.training_draws(draws), "calibrate")
        folder = out / f"{_slug(field)}_{v:g}" if out is not None else Path(".")
        if out is None:
            import tempfile

            folder = Path(tempfile.mkdtemp(prefix="calibrate_"))
        recs = [run_cell(entry, d, cfg, folder, log) for d in ds]
        rb = np.concatenate([r["per_run"]["hvu_rb"] for r in recs])
        table.append({"value": v, "hvu_survival_rb": float(rb.mean()),
                      "by_draw": [float(np.mean(r["per_run"]["hvu_rb"])) for r in recs]})
        log(f"  {task_name}: {field} = {v:g}: {controller} HVU survival (RB) {rb.mean():.3f} over {draws} training draws")
    best = min(table, key=lambda r: abs(r["hvu_survival_rb"] - 0.5))
    res = {"task": task_name, "field": field, "controller": controller, "draws": draws, "runs": cfg.runs,
           "table": table, "closest_to_half": best["value"]}
    if out is not None:
        write_json(out / "calibration.json", res)
    log(f"  closest to 0.5: {field} = {best['value']:g}")
    return res
