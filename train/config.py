"""Strict schema of training configs (``configs/train/*.yaml``) and ``--set`` overrides.

Every key is known: an unknown key, a wrong type or a bad value is a :class:`ConfigError`
naming the dotted field, the value and what is allowed. Numbers PyYAML reads as strings
(``3e-4``) are accepted as numbers. Scenario overrides are validated by the scenario schema and
SB3 hyperparameters against the algorithm's own signature.

Example::

    name: ppo_shared_small
    scenario: small_20v5
    layout: shared            # one policy for all defenders (batched VecEnv), or centralised
    algo: ppo                 # ppo | sac | td3
    algo_kwargs: {learning_rate: 3e-4, n_steps: 32, batch_size: 2048}
    policy: {net_arch: [128, 128], activation: tanh}
    env: {mode: P2, shaping_attackers: 0.02}
    n_envs: 64                # engagements stepped as one batch
    total_timesteps: 2e6      # SB3 timesteps: slot decisions (shared layout: engagement x defender)
    seed: 0
    eval: {freq: 2e5, episodes: 100, mode: P0}
    checkpoint: {freq: 1e5}
"""

from __future__ import annotations

import inspect
import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from agents.spec import (
    DRAW_PLAN,
    NonNeg,
    NonNegInt,
    PolicySpec,
    PosInt,
    Strict,
    algo_class,
)
from agents.spec import to_number as _num
from swarm_env import ScenarioError, load_scenario
from swarm_env.sim.scenario import config_root

__all__ = ["ConfigError", "TrainConfig", "algo_class", "apply_overrides", "format_validation_error", "load_train_config",
           "read_config"]


class ConfigError(ValueError):
    """An invalid training config; the message names the field."""



class EvalSection(Strict):
    """Periodic P0 evaluation during training; the best model is kept."""

    freq: NonNegInt = 100_000  # timesteps between evaluations (0: only at the end)
    episodes: PosInt = 100  # realisations per evaluation (one batch)
    mode: Literal["P0", "P1", "P2", "P3"] = "P0"
    layout_seed: NonNegInt | None = 0  # one shared layout (None: every realisation its own)
    seed: NonNegInt = 12345


class PretrainSection(Strict):
    """Behaviour cloning from a heuristic before RL (a warm start).

    With the default scenarios a near-stationary initial policy never meets the swarm, so the
    HVU is always lost and no attacker is destroyed: the RL signal is exactly zero. Cloning a
    heuristic (``greedy``: pursuit with one-to-one assignment) first puts the policy where the
    reward lives; RL then improves on it under the evaluated model.
    """

    controller: str = "greedy"
    decisions: PosInt = 240  # decisions of the VecEnv driven by the heuristic (all slots at once)
    epochs: PosInt = 20
    batch_size: PosInt = 1024
    lr: Annotated[float, BeforeValidator(_num), Field(gt=0)] = 1e-3
    # PPO only: after cloning, PPO updates of the critic alone (actor and log_std frozen) for this many
    # timesteps, so the first actor update sees advantages of a trained critic; the run's count starts after
    critic_timesteps: NonNegInt = 0


class AnchorSection(Strict):
    """A decaying behaviour-cloning penalty to a teacher during PPO (fine-tuning from a distilled
    student without forgetting it at once): after each PPO update, ``epochs`` passes of Adam at the
    policy's learning rate times ``coef(t)`` on ``MSE(actor mean, teacher action)`` over the states of the
    last rollout, the teacher (any controller spec, e.g. a ``swarm train`` run folder of the DAgger
    student) labelling each decision as the rollout is collected; ``coef`` decays linearly from
    ``coef`` to 0 over ``decay_timesteps`` (:class:`train.trainers.sb3.AnchorPenalty`)."""

    controller: str
    coef: NonNeg = 1.0
    decay_timesteps: PosInt = 500_000
    epochs: PosInt = 1
    batch_size: PosInt = 2048


class APGSection(Strict):
    """Analytic policy gradients through the differentiable simulator (``algo: apg``, :mod:`train.trainers.apg`).

    Each iteration rolls the policy out in ``layouts`` engagements (the batch: attacker layouts
    against the defenders of ``env.layout_seed``, default 0) in ``mode`` from t = 0 to t_f, and
    takes one Adam step on the optimiser's J (:func:`agents.optimizer.log_hazard_objective`, the
    mean over the batch). ``window``: physics steps after which the state is detached (truncated
    backpropagation; None: through the whole engagement). For ``algo: apg``, ``eval.freq`` and
    ``checkpoint.freq`` count iterations.
    """

    iterations: PosInt = 60
    layouts: PosInt = 8  # attacker layouts per iteration (the batch)
    layout_pool: PosInt = 64  # distinct training layouts cycled through (training_layout_seeds)
    include_nominal: bool = True  # layout_seed's own attackers in every batch
    mode: Literal["P1", "P2", "P3"] = "P2"
    lr: Annotated[float, BeforeValidator(_num), Field(gt=0)] = 1e-3
    lr_final: Annotated[float, BeforeValidator(_num), Field(gt=0)] | None = None  # cosine decay to it
    grad_clip: Annotated[float, BeforeValidator(_num), Field(gt=0)] = 1.0
    window: PosInt | None = None
    w_attackers: NonNeg = 1.0
    w_defenders: NonNeg = 0.0
    # P0 branching: start each iteration's differentiable rollout from the state the current policy
    # reaches in a P0 realisation (no gradient) at a random decision time, Q = the realised alive
    # flags, and differentiate ``branch_window`` physics steps of ``mode`` from there (None: to
    # t_f). The policy then learns what to do after P0's random losses, which a rollout of P2 from
    # t = 0 never shows it (there the best open-loop plan is already optimal).
    branch_p0: bool = False
    branch_window: PosInt | None = 400
    # how the batch's engagements (layouts, P0 branch points) are combined into the loss:
    # "mean_log": the mean of each engagement's J (every engagement's hazard counts in relative
    # terms: one already safe counts as much as one in danger); "log_mean": log of the batch-mean
    # HVU loss probability 1 - exp(-H_0) minus w_att log of the batch-mean attackers destroyed
    # (the batch's estimate of what P0 measures: engagements in danger dominate the gradient)
    aggregate: Literal["mean_log", "log_mean"] = "mean_log"


class DaggerSection(Strict):
    """Distillation of a model-based teacher into the feedback policy by DAgger (``algo: dagger``,
    :mod:`train.trainers.dagger`; Ross, Gordon & Bagnell, AISTATS 2011).

    Each round rolls ``runs`` engagements out in ``mode`` (P0 by default: the losses feedback must
    answer) on ``layouts`` attacker layouts (the nominal one and the next ones of a pool of
    ``layout_pool`` training layouts), with the teacher (a controller spec, e.g. ``mpc:PLAN``)
    acting in the first ``teacher_rounds`` rounds and the student afterwards, the teacher running
    beside it and labelling every decision the student meets; the student is then fitted to all
    the labels gathered so far (``epochs`` passes, Adam at ``lr``). For ``algo: dagger``,
    ``eval.freq`` and ``checkpoint.freq`` count rounds.
    """

    teacher: str
    # "SUITE:TASK" (a task of configs/suites/SUITE.yaml): train on the task's TRAINING draws (each draw its
    # own scenario and positions; never a held-out one) instead of the scenario's layouts: `layouts` draws per
    # round from a pool of `layout_pool` (include_nominal does not apply); the teacher may then be
    # "mpc:draw_plan?..." (re-planning from each draw's own plan, policy.draw_plan) and the periodic
    # evaluation and select: run on validation draws of the task (eval_draws, select.layouts)
    task: str | None = None
    eval_draws: PosInt = 8
    rounds: PosInt = 4
    runs: PosInt = 200  # engagements per round (one batch), split evenly over the layouts
    layouts: PosInt = 1
    layout_pool: PosInt = 64
    include_nominal: bool = True
    teacher_rounds: PosInt = 1
    mode: Literal["P0", "P1", "P2", "P3"] = "P0"
    epochs: PosInt = 15
    batch_size: PosInt = 1024
    lr: Annotated[float, BeforeValidator(_num), Field(gt=0)] = 1e-3

    @model_validator(mode="after")
    def _check(self) -> DaggerSection:
        if self.runs % self.layouts:
            raise ValueError(f"dagger.runs ({self.runs}) must be a multiple of dagger.layouts ({self.layouts}): "
                             "every layout gets the same number of engagements")
        if not self.teacher.strip():
            raise ValueError("dagger.teacher: give the teacher's controller spec, e.g. 'mpc:runs/opt_small'")
        if self.task is not None and (self.task.count(":") != 1 or not all(self.task.split(":"))):
            raise ValueError(f"dagger.task: give SUITE:TASK (e.g. paper_calibrated:small_20v5), got {self.task!r}")
        if self.teacher.split("?")[0] == "mpc:draw_plan" and self.task is None:
            raise ValueError("dagger.teacher 'mpc:draw_plan...' re-plans from each task draw's plan: set dagger.task too")
        return self


class SelectSection(Strict):
    """Model selection on validation draws (:mod:`train.trainers.selection`): every periodic
    evaluation keeps its policy as a candidate; at the end all candidates meet the same ``layouts``
    training-distribution attacker layouts x ``runs`` P0 draws, and the run folder loads the final
    policy unless an earlier one is better by the ``level`` paired interval over the layouts."""

    layouts: PosInt = 32
    runs: PosInt = 16
    seed: NonNegInt = 2024
    level: Annotated[float, BeforeValidator(_num), Field(gt=0.5, lt=1)] = 0.95


class CheckpointSection(Strict):
    freq: NonNegInt = 100_000  # timesteps between checkpoints (0: only at the end)
    keep: PosInt = 3


class TrainConfig(PolicySpec):
    """A training config (``configs/train/*.yaml``): the :class:`~agents.spec.PolicySpec` of the policy it
    trains, and the trainer's own settings. Unknown keys are errors here."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "train"
    n_envs: PosInt = 16
    total_timesteps: PosInt = 100_000
    eval: EvalSection = EvalSection()
    checkpoint: CheckpointSection = CheckpointSection()
    select: SelectSection | None = None  # None: the run loads the best periodic evaluation (eval:)
    pretrain: PretrainSection | None = None
    anchor: AnchorSection | None = None
    apg: APGSection = APGSection()
    dagger: DaggerSection | None = None
    device: str = "cpu"
    torch_threads: PosInt | None = None

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        try:
            load_scenario(self.scenario, **self.scenario_overrides)
        except ScenarioError as exc:
            raise ValueError(f"scenario / scenario_overrides: {exc}") from None
        if self.algo in ("apg", "dagger"):
            bad = [k for k, v in (("algo_kwargs", self.algo_kwargs), ("pretrain", self.pretrain),
                                  ("anchor", self.anchor)) if v]
            if bad or self.layout != "shared":
                raise ValueError(f"algo {self.algo} trains one policy shared by the defenders (layout: shared) with "
                                 f"the {self.algo}: section's settings; remove {bad or ['layout']}")
            if self.algo == "dagger" and self.dagger is None:
                raise ValueError("algo dagger needs a dagger: section with its teacher, e.g. "
                                 "dagger: {teacher: 'mpc:runs/opt_small'}")
            task = self.dagger.task if self.dagger is not None else None
            if self.policy.residual == DRAW_PLAN and task is None:
                raise ValueError(f"policy.residual: {DRAW_PLAN} (each draw's own plan) needs the draws of a task: set "
                                 "dagger.task: SUITE:TASK (algo: dagger)")
            if task is not None and (self.policy.residual or "").startswith("plan:"):
                raise ValueError(f"policy.residual: {self.policy.residual!r} is one layout's plan, but dagger.task trains "
                                 f"on a task's draws (every draw its own positions): use residual: {DRAW_PLAN} with "
                                 "policy.draw_plan, a heuristic (greedy), or none")
            if task is not None and (self.env.layout_seed is not None or self.env.attacker_layouts is not None):
                raise ValueError("env.layout_seed / env.attacker_layouts: the draws of dagger.task give every "
                                 "engagement's positions; remove them")
            return self
        if self.policy.residual == DRAW_PLAN:
            raise ValueError(f"policy.residual: {DRAW_PLAN} is trained by algo: dagger with dagger.task (got algo: "
                             f"{self.algo})")
        if self.dagger is not None:
            raise ValueError(f"dagger: is the section of algo dagger, not of algo {self.algo}; remove it or set algo: dagger")
        if self.anchor is not None and self.algo != "ppo":
            raise ValueError(f"anchor: (a BC penalty after each PPO update) needs algo: ppo, got algo: {self.algo}; remove it")
        managed = sorted(set(self.algo_kwargs) & _MANAGED)
        if managed:
            raise ValueError(f"algo_kwargs: {managed} are set by the trainer (use the config's own fields)")
        if set(self.algo_kwargs) <= SB3_HYPERPARAMETERS[self.algo]:  # known without importing SB3 (and torch)
            return self
        cls = algo_class(self.algo)
        allowed = sb3_hyperparameters(cls)
        unknown = sorted(set(self.algo_kwargs) - allowed)
        if unknown:
            raise ValueError(
                f"algo_kwargs: unknown hyperparameter(s) {unknown} for {cls.__name__}; allowed: {sorted(allowed)}"
            )
        return self

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of the environments (every face takes the same)."""
        e = self.env.model_dump()
        out = {"scenario": self.scenario, **self.scenario_overrides, "mode": e.pop("mode"), "obs_clip": e.pop("obs_clip")}
        n_layouts = e.pop("attacker_layouts")
        out.update({k: v for k, v in e.items() if v is not None})
        if n_layouts is not None:
            from swarm_env.sim.rng import training_layout_seeds

            out["attacker_layouts"] = training_layout_seeds(n_layouts, offset=self.seed)
        return out

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump()


# trainer-owned arguments of the SB3 constructors
_MANAGED = {"policy", "env", "seed", "verbose", "tensorboard_log", "policy_kwargs", "device", "_init_setup_model"}
#: the hyperparameters of SB3 2.x's PPO / SAC / TD3 a config may set (their constructors' parameters less
#: :data:`_MANAGED`): a config that sets only these is checked without importing SB3 (torch); any other key
#: is looked up in the installed SB3's signature. tests/train/test_first_minutes.py checks they agree.
SB3_HYPERPARAMETERS: dict[str, frozenset[str]] = {
    "ppo": frozenset({"batch_size", "clip_range", "clip_range_vf", "ent_coef", "gae_lambda", "gamma", "learning_rate",
                      "max_grad_norm", "n_epochs", "n_steps", "normalize_advantage", "rollout_buffer_class",
                      "rollout_buffer_kwargs", "sde_sample_freq", "stats_window_size", "target_kl", "use_sde",
                      "vf_coef"}),
    "sac": frozenset({"action_noise", "batch_size", "buffer_size", "ent_coef", "gamma", "gradient_steps",
                      "learning_rate", "learning_starts", "n_steps", "optimize_memory_usage", "replay_buffer_class",
                      "replay_buffer_kwargs", "sde_sample_freq", "stats_window_size", "target_entropy",
                      "target_update_interval", "tau", "train_freq", "use_sde", "use_sde_at_warmup"}),
    "td3": frozenset({"action_noise", "batch_size", "buffer_size", "gamma", "gradient_steps", "learning_rate",
                      "learning_starts", "n_steps", "optimize_memory_usage", "policy_delay", "replay_buffer_class",
                      "replay_buffer_kwargs", "stats_window_size", "target_noise_clip", "target_policy_noise", "tau",
                      "train_freq"}),
}


def sb3_hyperparameters(cls: Any) -> set[str]:
    """The hyperparameters the installed SB3 class ``cls`` takes (its constructor's parameters less the managed)."""
    return set(inspect.signature(cls.__init__).parameters) - _MANAGED - {"self"}



def apply_overrides(data: dict[str, Any], items: list[str] | None) -> dict[str, Any]:
    """Apply ``--set a.b=value`` items (values parsed as YAML) to a nested dict copy."""
    import copy

    out = copy.deepcopy(data)
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set algo_kwargs.learning_rate=1e-4")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            nxt = node.get(p)
            if nxt is None:
                nxt = node[p] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {key}: {p!r} is not a section")
            node = nxt
        node[parts[-1]] = yaml.safe_load(value)
    return out


def _fields_at(model: Any, loc: tuple) -> list[str]:
    """The field names of the (nested) pydantic model at ``loc`` inside ``model`` (empty if unknown)."""
    import typing

    for part in loc:
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return []
        cands = [field.annotation, *typing.get_args(field.annotation)]
        model = next((c for c in cands if isinstance(c, type) and issubclass(c, BaseModel)), None)
        if model is None:
            return []
    return list(getattr(model, "model_fields", {}))


def format_validation_error(exc: ValidationError, kind: str, source: str, model: Any = None,
                            overrides: list[str] | None = None) -> str:
    """One line per invalid field of a config (``kind``: "training", "comparison", "sweep"): the dotted
    field, the value and what is allowed; an unknown key with its closest known one (did you mean)
    and, with ``model`` (the config's pydantic class), the keys allowed there; an error in a key
    that a ``--set`` gave says so."""
    import difflib

    given = {item.split("=", 1)[0].strip(): item for item in overrides or [] if "=" in item}
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            known = _fields_at(model, err["loc"][:-1]) if model is not None else []
            close = difflib.get_close_matches(str(err["loc"][-1]), known, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            where = f" (known keys{' of ' + '.'.join(map(str, err['loc'][:-1])) if len(err['loc']) > 1 else ''}: " \
                    f"{', '.join(known)})" if known else ""
            line = f"unknown key {loc!r}{hint}{where}"
        elif loc:
            line = f"{loc} = {err.get('input')!r}: {msg}"
        else:
            line = msg
        item = next((v for k, v in given.items() if loc == k or loc.startswith(k + ".") or k.startswith(loc + ".")), None)
        lines.append(f"{line} (from --set {item})" if item else line)
    return f"invalid {kind} config ({source}):\n  " + "\n  ".join(lines)


def config_dir() -> Path:
    """Folder of the named configs: ``$SWARM_CONFIG_DIR`` (a user's own, with ``train/`` and
    ``experiments/`` inside) or the shipped ones (:func:`swarm_env.sim.scenario.config_root`)."""
    env = os.environ.get("SWARM_CONFIG_DIR")
    return Path(env) if env else config_root()


def config_path(spec: str | os.PathLike[str], subdir: str) -> Path:
    """The file a config spec names: a path to a file, else ``configs/SUBDIR/NAME.yaml`` (a folder named like
    the config, e.g. a run folder, never shadows it)."""
    path = Path(spec)
    named = config_dir() / subdir / f"{spec}.yaml"
    if path.is_dir() and not (named.is_file() and len(path.parts) == 1):
        return path  # a folder given as a path: read_config says it is one
    if not path.is_file() and not path.suffix:
        path = named
    return path


def read_config(spec: str | os.PathLike[str] | dict[str, Any], subdir: str, kind: str,
                overrides: list[str] | None = None, pattern: str = "*.yaml") -> tuple[dict[str, Any], str]:
    """The mapping of a config given by name (``configs/SUBDIR/NAME.yaml``), path or dict, with
    ``--set`` overrides applied, and a label of its source for error messages."""
    if isinstance(spec, dict):
        data, source = spec, "mapping"
    else:
        path = config_path(spec, subdir)
        if path.is_dir():
            raise ConfigError(f"{kind} config {str(spec)!r} is a directory, expected a YAML file or a config name")
        if not path.exists():
            known = sorted(p.stem for p in (config_dir() / subdir).glob(pattern))
            raise ConfigError(f"{kind} config {str(spec)!r} not found; give a path or one of {known}")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(data).__name__}")
        data.setdefault("name", path.stem)
        source = str(path)
    return apply_overrides(data, overrides), source


_PLAN_COMMAND = re.compile(r"#\s*The plan first:\s*(swarm optimize .*?--out\s+(\S+))\s*$", re.M)


def plan_paths(cfg: TrainConfig) -> list[tuple[str, str]]:
    """The plans (``swarm optimize`` run folders or trajectory files) a config reads: ``(field, path)`` from
    ``policy.residual: plan:PATH`` and ``dagger.teacher: mpc:PATH`` / ``plan:PATH``."""
    out = []
    specs = [("policy.residual", cfg.policy.residual)]
    if cfg.dagger is not None:
        specs.append(("dagger.teacher", cfg.dagger.teacher))
    for field, spec in specs:
        kind, colon, rest = (spec or "").partition(":")
        path = rest.partition("?")[0]
        if colon and kind in ("plan", "mpc") and path and path != DRAW_PLAN:
            out.append((field, path))
    return out


def check_plans(cfg: TrainConfig, source: str | os.PathLike[str] | None = None) -> None:
    """Refuse a config whose plan is missing, naming the command that builds it (the shipped configs say
    it in a ``# The plan first: swarm optimize ... --out PATH`` line; else the default optimisation of the
    config's scenario). Relative plan paths are read from the current folder."""
    commands: dict[str, str] = {}
    if source is None:  # a shipped (or $SWARM_CONFIG_DIR) config of that name says how its plan is built
        source = config_dir() / "train" / f"{cfg.name}.yaml"
    if Path(source).is_file():
        commands = {m.group(2): m.group(1) for m in _PLAN_COMMAND.finditer(Path(source).read_text())}
    for field, path in plan_paths(cfg):
        p = Path(path)
        if p.is_file() or (p / "trajectory.npz").is_file():
            continue
        build = commands.get(path) or f"swarm optimize --scenario {cfg.scenario} --mode P2 --out {path}"
        where = "" if p.is_absolute() else f" (relative to the current folder, {Path.cwd()})"
        raise ValueError(f"{field} reads the plan {path}, which does not exist{where}: build it first with "
                         f"`{build}`")


def load_train_config(spec: str | os.PathLike[str] | dict[str, Any], overrides: list[str] | None = None) -> TrainConfig:
    """Load ``configs/train/NAME.yaml`` (by name or path) or a dict, apply ``--set`` overrides, validate."""
    data, source = read_config(spec, "train", "training", overrides)
    try:
        return TrainConfig(**data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, "training", source, TrainConfig, overrides)) from None

