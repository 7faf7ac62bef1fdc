"""The policy a training run describes: the part of a training config a controller needs.

A run folder of ``swarm train`` holds its training config (``config.yaml``); to rebuild the trained
policy as a controller (:class:`agents.policy.PolicyController`, :class:`agents.feedback.APGController`)
the agents need only part of it: the scenario, the layout (shared or centralised), the algorithm,
the network (:class:`PolicySection`), the observation settings (:class:`EnvSection`) and the
normalisation (:class:`NormalizeSection`). That part is :class:`PolicySpec`, defined here with its
sections and the number rules every config shares; the full training schema
(:class:`train.config.TrainConfig`) extends it. :func:`read_run_config` reads a run folder's.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

__all__ = ["ALGOS", "DRAW_PLAN", "SB3_ALGOS", "EnvSection", "NonNeg", "NonNegInt", "NormalizeSection", "PolicySection", "PolicySpec",
           "PosInt", "Strict", "algo_class", "is_run_folder", "read_run_config", "to_int", "to_number"]

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def to_number(v: Any) -> Any:
    if isinstance(v, bool):
        raise ValueError("a boolean is not a number")
    if isinstance(v, str) and _NUMBER.match(v.strip()):
        return float(v)
    return v


def to_int(v: Any) -> Any:
    v = to_number(v)
    if isinstance(v, float):
        if not v.is_integer():
            raise ValueError(f"{v!r} is not a whole number")
        return int(v)
    return v


PosInt = Annotated[int, BeforeValidator(to_int), Field(ge=1)]
NonNegInt = Annotated[int, BeforeValidator(to_int), Field(ge=0)]
NonNeg = Annotated[float, BeforeValidator(to_number), Field(ge=0, allow_inf_nan=False)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EnvSection(Strict):
    """Environment options (see :func:`swarm_env.envs.episode.make_config`)."""

    mode: Literal["P0", "P1", "P2", "P3"] = "P2"
    action_repeat: PosInt | None = None
    k_attackers: NonNegInt = 8
    k_defenders: NonNegInt = 4
    shaping_attackers: NonNeg = 0.0
    shaping_defenders: NonNeg = 0.0
    # the HVU's reward term: "survival" (change of Q_0; P0: of its alive flag), "log_survival" (change of
    # log Q_0; P0: of the log of its conditional survival along the path) or "conditional_survival"
    # (P0: change of that conditional survival, unbiased, no coin flip); swarm_env.envs.episode
    reward: Literal["survival", "log_survival", "conditional_survival"] = "survival"
    # the attacker shaping term: "realised" (decrease of the attackers' Q; P0: realised kills) or
    # "expected" (P0: expected kills of every physics step)
    attacker_shaping: Literal["realised", "expected"] = "realised"
    max_cycles: PosInt | None = None
    obs_clip: Annotated[float, BeforeValidator(to_number), Field(gt=0)] = 10.0
    # fixed layouts (a policy tied to one deployment, e.g. a residual on a plan): every engagement
    # starts from layout_seed's defenders, facing its attackers or K sampled training layouts
    # (swarm_env.sim.rng.training_layout_seeds, never the held-out ones); evaluations use layout_seed too
    layout_seed: NonNegInt | None = None
    attacker_layouts: PosInt | None = None

    @model_validator(mode="after")
    def _check_layouts(self) -> EnvSection:
        if self.attacker_layouts is not None and self.layout_seed is None:
            raise ValueError("env.attacker_layouts needs env.layout_seed (whose defenders face the attacker layouts)")
        return self


#: ``policy.residual`` of a policy whose base is each draw's own open-loop plan
DRAW_PLAN = "draw_plan"


class PolicySection(Strict):
    """Network and action parametrisation.

    ``residual``: the policy's action is added to a heuristic's (``greedy``, ``screen``), both in
    units of u_max and the sum clipped to the box: residual policy learning. The untrained policy
    (near-zero output) then already acts like the heuristic, and RL learns the correction.
    """

    residual: str | None = None
    # residual: draw_plan (a policy trained on a task's draws, train.trainers.dagger): the base is each
    # draw's own open-loop plan, optimised from the draw's initial state by this recipe (the keywords of
    # train.benchmark.draw_plan_points: mode, order, iters, lr, lr_final, objective, ...) and tracked
    # (agents.tracking.PlanTracker); whoever runs the policy builds the plan and calls set_base
    draw_plan: dict[str, Any] | None = None
    net_arch: list[PosInt] = [128, 128]
    # seconds ahead of the plan features (swarm_env.envs.observations.plan_observations) appended to the
    # observation of a residual on a plan (residual: plan:PATH); None: no plan features
    plan_lookahead: NonNeg | None = None
    activation: Literal["tanh", "relu"] = "tanh"
    log_std_init: Annotated[float, BeforeValidator(to_number)] | None = None
    # SB3 PPO, shared layout: "central" gives the value function the global state and the defender's
    # id while the actor keeps its own observation (agents.central_critic, MAPPO); "local" (default)
    # the defender's observation only. value_norm: the value head in units of running return
    # statistics. Either of critic: central / value_norm: true builds agents.central_critic's
    # policy on the VecEnv's critic_state rows (so a local / central pair differs in nothing else)
    critic: Literal["local", "central"] = "local"
    value_norm: bool = False
    value_norm_beta: Annotated[float, BeforeValidator(to_number), Field(ge=0, lt=1)] = 0.95

    @model_validator(mode="after")
    def _check_draw_plan(self) -> PolicySection:
        if (self.residual == DRAW_PLAN) != (self.draw_plan is not None):
            raise ValueError(f"policy.residual: {DRAW_PLAN} and policy.draw_plan go together (the per-draw plan's "
                             f"recipe, e.g. {{mode: P2, iters: 20, order: 7}}); got residual: {self.residual!r}, "
                             f"draw_plan: {self.draw_plan!r}")
        return self

    @property
    def critic_policy(self) -> bool:
        """The policy is :class:`agents.central_critic.CentralCriticPolicy` on critic_state rows."""
        return self.critic == "central" or self.value_norm


class NormalizeSection(Strict):
    obs: bool = True
    reward: bool = False
    clip_obs: Annotated[float, BeforeValidator(to_number), Field(gt=0)] = 10.0



SB3_ALGOS = ("ppo", "sac", "td3")
ALGOS = (*SB3_ALGOS, "apg", "dagger")


def algo_class(name: str):
    """The Stable-Baselines3 class of an SB3 algorithm name (``apg`` and ``dagger`` are the project's own)."""
    from stable_baselines3 import PPO, SAC, TD3

    if name in ("apg", "dagger"):
        raise ValueError(f"algo {name} is the project's own trainer (train.trainers.{name}), not an SB3 class")
    return {"ppo": PPO, "sac": SAC, "td3": TD3}[name]


class PolicySpec(BaseModel):
    """The policy of a run: what rebuilding it as a controller needs (keys of a training config that
    are not listed here are the trainer's, and ignored)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    scenario: str = "small_20v5"
    scenario_overrides: dict[str, Any] = {}
    layout: Literal["shared", "centralised"] = "shared"
    algo: Literal["ppo", "sac", "td3", "apg", "dagger"] = "ppo"
    algo_kwargs: dict[str, Any] = {}
    policy: PolicySection = PolicySection()
    env: EnvSection = EnvSection()
    normalize: NormalizeSection = NormalizeSection()
    seed: NonNegInt = 0

    @model_validator(mode="after")
    def _check_critic(self) -> PolicySpec:
        if self.policy.critic_policy and (self.algo != "ppo" or self.layout != "shared"):
            raise ValueError(f"policy.critic: central / policy.value_norm need algo: ppo with layout: shared (a "
                             f"per-defender actor), got algo: {self.algo}, layout: {self.layout}; remove them or "
                             "change algo / layout")
        return self

    @field_validator("algo_kwargs", mode="before")
    @classmethod
    def _coerce_numbers(cls, v: Any) -> Any:
        if isinstance(v, dict):
            return {k: to_number(x) if isinstance(x, str) else x for k, x in v.items()}
        return v


def read_run_config(path: str | Path) -> tuple[Path, Path, PolicySpec]:
    """``(path, its run folder, the folder's PolicySpec)`` for a run folder or a file inside one."""
    p = Path(path)
    folder = p.parent if p.is_file() else p
    if not (folder / "config.yaml").exists():
        raise FileNotFoundError(f"{folder}: no config.yaml (not a `swarm train` run folder)")
    raw = yaml.safe_load((folder / "config.yaml").read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{folder / 'config.yaml'}: not a training config (expected a mapping)")
    return p, folder, PolicySpec(**raw.get("train", raw))


def is_run_folder(path: str | Path) -> bool:
    p = Path(path)
    if p.is_file():
        p = p.parent
    return (p / "config.yaml").exists() and any(
        (p / f).exists() for f in ("policy.pt", "best_policy.pt", "model.zip", "best_model.zip"))
