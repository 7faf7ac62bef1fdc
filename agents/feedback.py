"""Neural feedback policies trained by analytic policy gradients (``algo: apg``, :mod:`train.trainers.apg`).

:class:`FeedbackPolicy` is a small MLP shared by every defender: it maps one defender's
observation (:func:`swarm_env.envs.observations.defender_observations`, plus the plan features of
:func:`swarm_env.envs.observations.plan_observations` when it corrects a plan) to a normalised action
in [-1, 1]^3. :class:`APGController` drives a batch of engagements with it through the one
controller interface (``state -> u``), and is differentiable: ``Simulator.rollout(controller,
log_hazard=True)`` with gradients enabled gives the optimiser's J as a function of the policy's
weights (P1-P3), which is how :mod:`train.trainers.apg` trains it; evaluation runs the same object under
``no_grad`` in any mode, P0 included.

Decisions: the policy is queried every ``action_repeat`` physics steps (a decision every 0.5 s
by default, like the environments) and its output held in between. With a residual base
(``residual="plan:PATH"``, or any controller spec) the base is evaluated at **every physics step**
and the held correction added: ``u = clip(u_base / u_max + a_policy, -1, 1) * u_max``. The last
layer starts at zero, so the untrained policy is exactly its base (plan tracking: the plan's
result), or stationary defenders without one. Dead defenders (P0, P3) act with u = 0 and see the
absorbing zero observation.

Files (a ``swarm train`` run folder of ``algo: apg``): ``config.yaml``, ``policy.pt`` /
``best_policy.pt`` (``{"format", "state_dict", "obs_dim"}``: tensors and plain values, read with
``torch.load(weights_only=True)``). :meth:`APGController.load` rebuilds the network from
``config.yaml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from swarm_env import Scenario, SimState, Simulator
from swarm_env.envs.observations import PLAN_FEATURES, ObservationSpec, defender_observations, plan_observations

from .spec import DRAW_PLAN

__all__ = ["APG_POLICY_FORMAT", "APGController", "FeedbackPolicy", "build_policy", "load_apg_policy", "save_apg_policy"]

APG_POLICY_FORMAT = "swarm-engage apg policy v1"
_ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}


class FeedbackPolicy(torch.nn.Module):
    """MLP ``obs (..., obs_dim) -> tanh(.) (..., 3)``; the output layer starts at zero (zero action)."""

    def __init__(self, obs_dim: int, net_arch: list[int] | tuple[int, ...] = (128, 128), activation: str = "tanh") -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
        layers: list[torch.nn.Module] = []
        width = int(obs_dim)
        for h in net_arch:
            layers += [torch.nn.Linear(width, int(h)), _ACTIVATIONS[activation]()]
            width = int(h)
        out = torch.nn.Linear(width, 3)
        torch.nn.init.zeros_(out.weight)
        torch.nn.init.zeros_(out.bias)
        self.net = torch.nn.Sequential(*layers, out)
        self.obs_dim = int(obs_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class APGController:
    """A :class:`FeedbackPolicy` driving every defender of a batch (module docstring).

    Args:
        policy: the network (its ``obs_dim`` must match the observation built here).
        k_attackers, k_defenders, obs_clip: observation options (as the environments').
        action_repeat: physics steps per decision (None: a decision every 0.5 s).
        residual: controller spec of the base (``plan:PATH``, ``greedy`` ...), ``"draw_plan"`` (the base
            is each draw's own plan tracker, given by :meth:`set_base` before each reset), or None.
        draw_plan: with ``residual="draw_plan"``, the recipe of the per-draw plan (``policy.draw_plan``),
            kept for whoever builds the plans (``swarm benchmark``, the DAgger trainer).
        plan_lookahead: seconds ahead of the plan features (needs a base with ``targets(t)``, a
            plan tracker); None: no plan features.
        name: label in tables.
    """

    open_loop = False

    def __init__(self, policy: FeedbackPolicy, k_attackers: int = 8, k_defenders: int = 4, obs_clip: float = 10.0,
                 action_repeat: int | None = None, residual: str | None = None, plan_lookahead: float | None = None,
                 name: str = "apg", draw_plan: dict[str, Any] | None = None) -> None:
        if plan_lookahead is not None and not residual:
            raise ValueError("plan_lookahead needs a residual plan (residual='plan:PATH')")
        if (residual == DRAW_PLAN) != (draw_plan is not None):
            raise ValueError(f"residual={DRAW_PLAN!r} and draw_plan (the per-draw plan's recipe) go together")
        self.policy = policy
        self.k_attackers, self.k_defenders, self.obs_clip = k_attackers, k_defenders, obs_clip
        self.action_repeat = action_repeat
        self.residual, self.plan_lookahead = residual, plan_lookahead
        self.name = name
        self.draw_plan = dict(draw_plan) if draw_plan is not None else None
        self._given_base: Any = None  # residual="draw_plan": the draw's plan tracker (set_base)
        self.base: Any = None
        self.last_base: torch.Tensor | None = None  # the base's action at the last call
        self._spec: ObservationSpec | None = None
        self._a: torch.Tensor | None = None
        self._every, self._u_max, self._dt = 10, 1.0, 0.05

    @staticmethod
    def obs_dim(scenario: Scenario, k_attackers: int, k_defenders: int, plan_features: bool) -> int:
        spec = ObservationSpec.from_scenario(scenario, k_attackers, k_defenders)
        return spec.obs_dim + (PLAN_FEATURES if plan_features else 0)

    # -- construction from a run -----------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, best: bool = True, name: str | None = None) -> APGController:
        """From an ``algo: apg`` or ``algo: dagger`` run folder (or its ``policy.pt`` / ``best_policy.pt``)."""
        from .spec import read_run_config

        p, folder, cfg = read_run_config(path)
        if cfg.algo not in ("apg", "dagger"):
            raise ValueError(f"{folder}: a {cfg.algo} run, not an apg or dagger one")
        if p.is_file():
            file = p
        else:
            file = folder / ("best_policy.pt" if best and (folder / "best_policy.pt").exists() else "policy.pt")
        return cls.from_config(cfg, load_apg_policy(file, cfg), name=name or cfg.algo)

    @classmethod
    def from_config(cls, cfg: Any, policy: FeedbackPolicy | None = None, name: str = "apg") -> APGController:
        """The controller a training config (``TrainConfig``) describes; a fresh policy when none is given."""
        e, pol = cfg.env, cfg.policy
        if policy is None:
            policy = build_policy(cfg)
        return cls(policy, k_attackers=e.k_attackers, k_defenders=e.k_defenders, obs_clip=e.obs_clip,
                   action_repeat=e.action_repeat, residual=pol.residual, plan_lookahead=pol.plan_lookahead, name=name,
                   draw_plan=pol.draw_plan)

    def set_base(self, base: Any) -> None:
        """The base of a policy trained on a task's draws (``residual="draw_plan"``): the plan tracker of
        the draw about to be rolled out (call before :meth:`reset`, for every draw)."""
        if self.residual != DRAW_PLAN:
            raise ValueError(f"policy {self.name!r} has residual {self.residual!r}: only a residual on the draw's "
                             f"plan (residual: {DRAW_PLAN}) takes its base from set_base")
        self._given_base = base

    # -- controller interface --------------------------------------------------------------------
    def reset(self, sim: Simulator) -> None:
        sc = sim.scenario
        self._spec = ObservationSpec.from_scenario(sc, self.k_attackers, self.k_defenders, self.obs_clip)
        self._every = self.action_repeat or max(1, round(0.5 / sim.dt))
        self._u_max, self._dt = float(sc.defender_max_accel), float(sim.dt)
        self._a = None
        self.base = None
        if self.residual == DRAW_PLAN:
            if self._given_base is None:
                raise ValueError(f"policy {self.name!r} is a residual on each draw's own open-loop plan (policy.residual: "
                                 f"{DRAW_PLAN}): build the draw's plan and call set_base(PlanTracker(plan)) before "
                                 "reset (swarm benchmark and the DAgger trainer do; a plain scenario has no such plan)")
            self.base = self._given_base
            if hasattr(self.base, "reset"):
                self.base.reset(sim)
        elif self.residual:
            from agents import resolve_controller

            self.base = resolve_controller(self.residual, sc)
            if hasattr(self.base, "reset"):
                self.base.reset(sim)
            if self.plan_lookahead is not None and not hasattr(self.base, "targets"):
                raise ValueError(f"plan_lookahead: the residual base {self.residual!r} is not a plan (plan:PATH)")
        want = self._spec.obs_dim + (PLAN_FEATURES if self.plan_lookahead is not None else 0)
        if want != self.policy.obs_dim:
            raise ValueError(f"policy {self.name!r} expects observations of size {self.policy.obs_dim} but scenario "
                             f"{sc.name!r} (N={sc.n_attackers}, M={sc.n_defenders}) gives {want}: evaluate it on the "
                             "scenario (and plan) it was trained on")

    def observe(self, state: SimState) -> torch.Tensor:
        """(B, M, obs_dim) observations the policy sees (zeros for dead defenders)."""
        obs = defender_observations(state, self._spec)
        if self.plan_lookahead is not None:
            t = float(state.step.max()) * self._dt
            p0, v0 = self.base.targets(t)
            p1, v1 = self.base.targets(min(t + self.plan_lookahead, self._spec.t_final))
            obs = torch.cat([obs, plan_observations(state, self._spec, p0, v0, p1, v1).to(obs.dtype)], dim=-1)
        return obs * state.defender_alive[..., None].to(obs.dtype)

    def detach(self) -> None:
        """Cut the held action from the graph (at a truncated window's boundary)."""
        if self._a is not None:
            self._a = self._a.detach()

    def __call__(self, state: SimState) -> torch.Tensor:
        if self._spec is None:
            raise RuntimeError("APGController.reset(sim) must be called before use")
        k = int(state.step.max())
        if self._a is None or k % self._every == 0 or self._a.shape != state.defender_pos.shape:
            p = next(self.policy.parameters())
            obs = self.observe(state)
            self._a = self.policy(obs.to(p.dtype)).to(state.defender_pos.dtype)
        a = self._a
        if self.base is not None:
            self.last_base = self.base(state)  # read by train.trainers.dagger's recorder (the base runs once a step)
            a = (a + self.last_base.to(a.dtype) / self._u_max).clamp(-1.0, 1.0)
        return a * self._u_max * state.defender_alive[..., None].to(a.dtype)


def build_policy(cfg: Any, seed: int | None = None) -> FeedbackPolicy:
    """A fresh :class:`FeedbackPolicy` for a training config (its ``seed`` by default)."""
    from swarm_env import load_scenario

    sc = load_scenario(cfg.scenario, **cfg.scenario_overrides)
    dim = APGController.obs_dim(sc, cfg.env.k_attackers, cfg.env.k_defenders, cfg.policy.plan_lookahead is not None)
    gen_state = torch.random.get_rng_state()  # seeded init without leaving the global RNG changed
    try:
        torch.manual_seed(cfg.seed if seed is None else seed)
        return FeedbackPolicy(dim, list(cfg.policy.net_arch), cfg.policy.activation)
    finally:
        torch.random.set_rng_state(gen_state)


def save_apg_policy(policy: FeedbackPolicy) -> dict[str, Any]:
    """The file content of ``policy.pt`` (tensors and plain values)."""
    return {"format": APG_POLICY_FORMAT, "obs_dim": policy.obs_dim,
            "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()}}


def load_apg_policy(path: str | Path, cfg: Any) -> FeedbackPolicy:
    """The policy in ``path`` rebuilt from ``cfg`` (``torch.load(weights_only=True)``: no code runs)."""
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, or anything but tensors
        raise ValueError(f"{path}: not an apg policy file ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or data.get("format") != APG_POLICY_FORMAT:
        raise ValueError(f"{path}: not an apg policy file written by `swarm train` (format {APG_POLICY_FORMAT!r})")
    policy = build_policy(cfg)
    try:
        policy.load_state_dict(data["state_dict"])
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(f"{path}: does not match the architecture of config.yaml ({str(exc).splitlines()[0]})") from None
    policy.eval()
    return policy
