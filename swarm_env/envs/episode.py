"""Episode logic shared by every face: options, decision steps, reward, termination, truncation.

The ParallelEnv (B = 1), the centralised Gymnasium env (B = 1) and the SB3 VecEnv (B
engagements) all hold one :class:`EngagementCore` and call the same :meth:`EngagementCore.decide`;
nothing here loops over engagements. What a decision reads off the new state (reward,
termination, observation, info summary) is one pure :class:`Readout`, which the compiled decision
traces into the same graph as the physics steps.

Rules (MODEL.md, "Objective"; the issue's episode rules):

* One decision holds the (clipped) defender accelerations for ``action_repeat`` physics steps;
  when t_final is not a multiple of it, the last decision takes only the remaining steps.
* Team reward of a decision: ``Q_0(after) - Q_0(before)`` (its undiscounted episode sum is
  ``-(1 - Q_0(t_f))``), plus ``shaping_attackers * (decrease of sum attacker Q)`` minus
  ``shaping_defenders * (decrease of sum defender Q)``. In P0 the Q are the alive flags.
  ``reward="log_survival"`` (P1-P3) replaces the HVU's term by ``log Q_0(after) - log Q_0(before)``,
  minus the HVU's hazard over the decision: its episode sum is ``log Q_0(t_f)``, the negative of
  the optimisers' log H_0's argument, and it does not vanish where Q_0 is tiny (``Q_0`` itself
  does: once the HVU is all but lost the default reward is ~0 whatever the defenders do).
* P0 without the coin flip (``reward="conditional_survival"`` or ``"log_survival"`` in P0). The
  HVU is static and shoots nobody, so its own removal changes nothing else: along the realised
  path (attackers' and defenders' draws) its survival factor of physics step t is
  ``1 - p_0(t) = prod over living attackers (1 - d_hvu_i dt)`` and ``C(t) = prod (1 - p_0)`` is
  P(HVU alive at t | the path) (``exp(SimState.hvu_log_q)`` in P0). ``"conditional_survival"``
  rewards ``C(after) - C(before)``: the episode sum is ``C(t_f) - 1``, whose mean is the P0
  survival probability minus 1 (unbiased, as the coin flip's ``-1[destroyed]``, with far lower
  variance: Rao-Blackwell). ``"log_survival"`` rewards ``log C(after) - log C(before)``, the sum of
  the per-step ``log(1 - p_0(t))``: the episode sum is ``log C(t_f)`` (not unbiased for the
  survival, but additive and non-vanishing). In both the episode is the world conditioned on the
  HVU's survival: its destruction does not end the engagement (it ends when every attacker is
  destroyed, or at t_f) and the observations show the HVU alive (``hvu_q = 1``, what a policy sees
  while the HVU lives in evaluation); the critic features (view "critic") show ``C(t)``, on which
  the value of ``"conditional_survival"`` depends multiplicatively. (Before the fix of this issue
  ``log_survival`` was refused in P0: ``hvu_log_q`` was the log of the alive flag, 0 or -inf.)
* ``attacker_shaping="expected"`` (P0): the attacker term is the expected number of attackers
  destroyed, ``sum over physics steps and living attackers of (1 - r_i(t))`` (r_i the attacker's
  survival factor of the step), instead of the realised count (same mean, lower variance). The
  decision then runs its physics steps eagerly (it reads every step's factors). In P1-P3 the Q
  decrease already is the expected value: "expected" equals "realised" there.
* Termination of a whole engagement: P0 when the HVU is destroyed or every attacker is (only the
  latter with a conditional reward); P3 when every attacker has dropped below the threshold
  (nothing can change any more); never in P1 and P2. A single defender terminates when it is
  destroyed (P0) or drops (P3).
* Truncation: at t_final, or after ``max_cycles`` decisions, unless terminated.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ..sim import compilation
from ..sim.kernels import native
from ..sim.scenario import Scenario, load_scenario
from ..sim.simulator import SimState, Simulator
from .observations import ObservationSpec, defender_observations, global_state

__all__ = ["ATTACKER_SHAPING", "REWARDS", "SUMMARY_FIELDS", "DecisionResult", "EngagementCore", "EnvConfig", "Readout",
           "critic_dim", "critic_observations", "critic_space", "critic_view", "hvu_conditional", "make_config",
           "policy_view", "summary", "survivors"]

DECISION_SECONDS = 0.5


@dataclass(frozen=True)
class EnvConfig:
    """Resolved options of an environment (every face takes the same keyword arguments)."""

    scenario: Scenario
    action_repeat: int
    obs: ObservationSpec
    shaping_attackers: float = 0.0
    shaping_defenders: float = 0.0
    max_cycles: int | None = None
    device: str = "cpu"
    dtype: torch.dtype = torch.float32
    compile: bool = False
    reward: str = "survival"
    attacker_shaping: str = "realised"

    @property
    def mode(self) -> str:
        return self.scenario.mode

    @property
    def hvu_conditional(self) -> bool:
        """P0 with a reward on the HVU's conditional survival (the module docstring)."""
        return hvu_conditional(self.scenario.mode, self.reward)

    @property
    def expected_kills(self) -> bool:
        """P0 with the expected-kill attacker shaping (the decision runs eagerly, step by step)."""
        return self.scenario.mode == "P0" and self.attacker_shaping == "expected" and self.shaping_attackers != 0.0

    @property
    def n_decisions(self) -> int:
        """Decisions from t = 0 to t_final (the last one may be short)."""
        return -(-self.scenario.n_steps // self.action_repeat)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.to_dict(),
            "action_repeat": self.action_repeat,
            "k_attackers": self.obs.k_attackers,
            "k_defenders": self.obs.k_defenders,
            "shaping_attackers": self.shaping_attackers,
            "shaping_defenders": self.shaping_defenders,
            "max_cycles": self.max_cycles,
            "reward": self.reward,
            "attacker_shaping": self.attacker_shaping,
        }


ENV_OPTIONS = (
    "scenario", "mode", "action_repeat", "k_attackers", "k_defenders", "shaping_attackers",
    "shaping_defenders", "max_cycles", "obs_clip", "device", "dtype", "compile", "reward", "attacker_shaping",
)
REWARDS = ("survival", "log_survival", "conditional_survival")
ATTACKER_SHAPING = ("realised", "expected")


def hvu_conditional(mode: str, reward: str) -> bool:
    """P0 with a reward on the HVU's conditional survival along the path (module docstring)."""
    return mode == "P0" and reward in ("log_survival", "conditional_survival")


def make_config(
    scenario: Scenario | str | dict | None = "small_20v5",
    mode: str | None = None,
    action_repeat: int | None = None,
    k_attackers: int = 8,
    k_defenders: int = 4,
    shaping_attackers: float = 0.0,
    shaping_defenders: float = 0.0,
    max_cycles: int | None = None,
    obs_clip: float = 10.0,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    compile: bool | None = None,
    reward: str = "survival",
    attacker_shaping: str = "realised",
    **overrides: Any,
) -> EnvConfig:
    """Resolve the keyword arguments every face accepts.

    Args:
        scenario: a scenario name, YAML path, mapping or :class:`Scenario`.
        mode: "P0" ... "P3" (default the scenario's).
        action_repeat: physics steps per decision (default ``round(0.5 / dt)``, a decision
            every 0.5 s).
        k_attackers, k_defenders: observation sizes (nearest attackers / other defenders).
        shaping_attackers, shaping_defenders: optional shaping weights (default 0).
        max_cycles: truncate after this many decisions (default: at t_final only).
        obs_clip: scaled positions and velocities are clipped to +-obs_clip.
        device, dtype: of the simulator.
        compile: run each decision (``action_repeat`` physics steps and the :class:`Readout`)
            as one ``torch.compile``'d function (:meth:`Simulator.decide` with
            ``compiled=True``): several times faster per decision at small batches, the same
            results to float rounding. None (the default) means True unless the environment
            variable ``SWARM_NO_COMPILE`` is set; False runs eagerly. The first ``step`` never waits
            for the compiler: the configuration's package is loaded from the cache
            (:func:`swarm_env.sim.compilation.compile_cache_dir`) or, the first time, built in a
            background process while the decisions run eagerly, with one logged notice
            (``swarm warmup`` builds them ahead; ``SWARM_COMPILE_WAIT=1`` waits). A short last decision (t_final not a
            multiple of ``action_repeat``) runs eagerly rather than compiling a second function.
            Falls back to eager with one warning when compilation fails or no C++ compiler is
            found (or, for an explicit True, when ``SWARM_NO_COMPILE`` is set).
        reward: "survival" (the HVU's term is the change of Q_0, default; in P0 of its alive
            flag), "log_survival" (the change of log Q_0: minus the hazard; in P0 of the log of
            the HVU's conditional survival along the path) or "conditional_survival" (in P0 the
            change of that conditional survival, unbiased for the survival; in P1-P3 the same as
            "survival"); module docstring.
        attacker_shaping: "realised" (default: the decrease of the attackers' Q, in P0 the
            realised kills) or "expected" (in P0 the expected kills of every physics step).
        **overrides: any :class:`Scenario` field (``t_final=5``, ``n_attackers=10``, ...).

    Raises:
        TypeError: an unknown keyword (named, with the known ones).
        ValueError: an invalid value.
    """
    unknown = sorted(k for k in overrides if k not in Scenario.model_fields)
    if unknown:
        # Python's own wording ("got an unexpected keyword argument 'frameskip'"): clients such as
        # TorchRL's GymEnv match it to retry without an optional keyword
        raise TypeError(
            "environment got " + " and ".join(f"an unexpected keyword argument {k!r}" for k in unknown)
            + ": not an environment option "
            f"({', '.join(ENV_OPTIONS)}) nor a Scenario field ({', '.join(Scenario.model_fields)})"
        )
    if mode is not None:
        overrides["mode"] = mode
    sc = load_scenario(scenario, **overrides)
    if action_repeat is None:
        action_repeat = max(1, round(DECISION_SECONDS / sc.dt))
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive int (physics steps per decision), got {action_repeat!r}")
    if max_cycles is not None and (isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1):
        raise ValueError(f"max_cycles must be a positive int or None, got {max_cycles!r}")
    for name, w in (("shaping_attackers", shaping_attackers), ("shaping_defenders", shaping_defenders)):
        if isinstance(w, bool) or not isinstance(w, (int, float)) or w != w or abs(w) == float("inf"):
            raise ValueError(f"{name} must be a finite number, got {w!r}")
    if compile is None:
        compile = not os.environ.get("SWARM_NO_COMPILE")
    if not isinstance(compile, bool):
        raise ValueError(f"compile must be True, False or None (default: on unless SWARM_NO_COMPILE), got {compile!r}")
    if reward not in REWARDS:
        raise ValueError(f"reward must be one of {', '.join(map(repr, REWARDS))}, got {reward!r}")
    if attacker_shaping not in ATTACKER_SHAPING:
        raise ValueError(f"attacker_shaping must be one of {', '.join(map(repr, ATTACKER_SHAPING))}, "
                         f"got {attacker_shaping!r}")
    obs = ObservationSpec.from_scenario(sc, k_attackers=k_attackers, k_defenders=k_defenders, clip=obs_clip)
    return EnvConfig(sc, action_repeat, obs, float(shaping_attackers), float(shaping_defenders), max_cycles,
                     str(device), dtype, bool(compile), reward, attacker_shaping)


SUMMARY_FIELDS = ("hvu_q", "hvu_alive", "attackers_alive", "defenders_alive", "attackers_q_sum", "defenders_q_sum", "t")
"""Columns of :func:`summary` (the info every face reports)."""
_SUMMARY_INT = ("attackers_alive", "defenders_alive")


def summary(st: SimState) -> torch.Tensor:
    """(B, 7) float64: HVU Q, HVU alive, attackers / defenders alive, their Q sums, t (:data:`SUMMARY_FIELDS`)."""
    return torch.stack([
        st.hvu_q.double(), st.hvu_alive.double(), st.attacker_alive.sum(-1).double(),
        st.defender_alive.sum(-1).double(), st.attacker_q.double().sum(-1), st.defender_q.double().sum(-1),
        st.t.double(),
    ], dim=-1)


def summary_dict(row: Sequence[float]) -> dict[str, Any]:
    """One row of :func:`summary` as the info dict (Python numbers; flags bool, counts int)."""
    out: dict[str, Any] = dict(zip(SUMMARY_FIELDS, (float(v) for v in row), strict=True))
    out["hvu_alive"] = bool(out["hvu_alive"])
    for k in _SUMMARY_INT:
        out[k] = int(out[k])
    return out


def survivors(st: SimState) -> dict[str, Any]:
    """Info of engagement 0 of ``st``: HVU Q and the survivors (Python numbers)."""
    return summary_dict(summary(st)[0].tolist())


def _active(mode: str, st: SimState) -> torch.Tensor:
    """(B, M) defenders that act: P0 alive, P3 above the threshold, P1/P2 all."""
    if mode in ("P0", "P3"):
        return st.defender_alive
    return torch.ones_like(st.defender_alive)


def _terminal(mode: str, st: SimState, conditional: bool = False) -> torch.Tensor:
    """(B,) engagements in a terminal state (the module docstring's rules)."""
    if mode == "P0":
        if conditional:  # the world conditioned on the HVU's survival: only the attackers' end counts
            return ~st.attacker_alive.any(-1)
        return ~st.hvu_alive | ~st.attacker_alive.any(-1)
    if mode == "P3":
        return ~st.attacker_alive.any(-1)
    return torch.zeros_like(st.hvu_alive)


def _reward(before: SimState, after: SimState, shaping_attackers: float, shaping_defenders: float,
            kind: str = "survival") -> torch.Tensor:
    """The team reward of a decision (module docstring); ``shaping_attackers = 0`` leaves the
    attacker term to the caller (the expected-kill shaping)."""
    if kind == "log_survival":
        r = after.hvu_log_q.double() - before.hvu_log_q.double()
    elif kind == "conditional_survival":
        r = torch.exp(after.hvu_log_q.double()) - torch.exp(before.hvu_log_q.double())
    else:
        r = after.hvu_q.double() - before.hvu_q.double()
    if shaping_attackers:
        r = r + shaping_attackers * (before.attacker_q.double().sum(-1) - after.attacker_q.double().sum(-1))
    if shaping_defenders:
        r = r - shaping_defenders * (before.defender_q.double().sum(-1) - after.defender_q.double().sum(-1))
    return r


def policy_view(st: SimState, conditional: bool) -> SimState:
    """The state a policy observes: with a conditional reward (P0) the HVU shows alive (``hvu_q = 1``),
    as it is whenever a decision still matters in evaluation."""
    if not conditional:
        return st
    return replace(st, hvu_q=torch.ones_like(st.hvu_q))


def critic_view(st: SimState, conditional: bool) -> SimState:
    """The state a critic reads: with a conditional reward (P0) ``hvu_q`` is the HVU's conditional
    survival ``C(t) = exp(hvu_log_q)`` (the value of "conditional_survival" scales with it)."""
    if not conditional:
        return st
    return replace(st, hvu_q=torch.exp(st.hvu_log_q))


def critic_dim(spec: ObservationSpec) -> int:
    """Width of :func:`critic_observations`: the defender's observation, the global state, its one-hot id."""
    return spec.obs_dim + spec.state_dim + spec.n_defenders


def critic_space(spec: ObservationSpec) -> spaces.Box:
    """The Box of :func:`critic_observations` rows."""
    o_lo, o_hi = spec.obs_bounds()
    s_lo, s_hi = spec.state_bounds()
    m = spec.n_defenders
    return spaces.Box(np.concatenate([o_lo, s_lo, np.zeros(m, np.float32)]),
                      np.concatenate([o_hi, s_hi, np.ones(m, np.float32)]), dtype=np.float32)


def critic_observations(st: SimState, spec: ObservationSpec, conditional: bool = False) -> torch.Tensor:
    """(B, M, :func:`critic_dim`): per defender its own observation (what the actor reads, first
    ``spec.obs_dim`` columns), then the global state and the defender's one-hot id (what only a
    centralised critic reads: :class:`agents.central_critic.CentralCriticPolicy`)."""
    obs = defender_observations(policy_view(st, conditional), spec)
    g = global_state(critic_view(st, conditional), spec)
    b, m = obs.shape[:2]
    eye = torch.eye(m, dtype=obs.dtype, device=obs.device)
    return torch.cat([obs, g[:, None, :].expand(b, m, -1), eye[None].expand(b, m, m)], dim=-1)


@dataclass(frozen=True)
class Readout:
    """What the episode rules and a face read off the states around a decision.

    A pure, hashable function ``(before, after) -> (reward, terminated, active_after, summary,
    observation)`` handed to :meth:`Simulator.decide`: with ``compile=True`` it runs inside the
    compiled decision (one fused graph with the physics), eagerly it runs after the steps; the
    same code either way. ``view`` picks the observation: "defenders" (per defender, (B, M,
    obs_dim)), "global" (the global state, (B, state_dim)), "critic" (per defender its observation,
    the global state and its id, :func:`critic_observations`) or "none" (an empty tensor).
    ``expected_kills``: the attacker shaping is added by the caller (:class:`EngagementCore`).
    """

    mode: str
    shaping_attackers: float
    shaping_defenders: float
    obs: ObservationSpec
    view: str = "defenders"
    reward: str = "survival"
    expected_kills: bool = False

    @property
    def conditional(self) -> bool:
        return hvu_conditional(self.mode, self.reward)

    def observe(self, st: SimState) -> torch.Tensor:
        if self.view == "defenders":
            return defender_observations(policy_view(st, self.conditional), self.obs).to(torch.float32)
        if self.view == "global":
            return global_state(policy_view(st, self.conditional), self.obs).to(torch.float32)
        if self.view == "critic":
            return critic_observations(st, self.obs, self.conditional).to(torch.float32)
        return st.hvu_q.new_zeros(st.hvu_q.shape[0], 0, dtype=torch.float32)

    def __call__(self, before: SimState, after: SimState) -> tuple[torch.Tensor, ...]:
        shaping_attackers = 0.0 if self.expected_kills else self.shaping_attackers
        return (
            _reward(before, after, shaping_attackers, self.shaping_defenders, self.reward),
            _terminal(self.mode, after, self.conditional),
            _active(self.mode, after),
            summary(after),
            self.observe(after),
        )


@dataclass(frozen=True)
class DecisionResult:
    """Outcome of one decision for each of the B engagements (tensors, batch first).

    Attributes:
        before, after: states at the start and end of the decision.
        reward: (B,) float64 team reward.
        terminated: (B,) the whole engagement terminated.
        truncated: (B,) t_final or max_cycles reached (and not terminated).
        active_before, active_after: (B, M) defenders that act (P0: alive, P3: above the
            threshold, P1/P2: all).
        died: (B, M) defenders that stopped being active during this decision.
        summary: (B, 7) float64 :func:`summary` of ``after``.
        observation: the readout's observation of ``after`` (float32, on the simulator's device
            unlike the other fields; see :class:`Readout`).
    """

    before: SimState
    after: SimState
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    active_before: torch.Tensor
    active_after: torch.Tensor
    died: torch.Tensor
    summary: torch.Tensor
    observation: torch.Tensor

    @property
    def ended(self) -> torch.Tensor:
        return self.terminated | self.truncated


class EngagementCore:
    """B engagements with the decision-level episode rules (see the module docstring)."""

    def __init__(self, config: EnvConfig, batch_size: int = 1, seed: int | Sequence[int] | None = None) -> None:
        self.config = config
        if compilation.background_builds_enabled():
            # a native library missing from the cache is built in a background thread: the first step
            # runs the torch step meanwhile (not 15-20 s of C compiler); SWARM_COMPILE_WAIT=1 waits
            native.build_in_background(True)
        self.sim = Simulator(config.scenario, batch_size=batch_size, seed=seed, device=config.device, dtype=config.dtype)
        self.batch_size = batch_size
        self.mode = config.scenario.mode
        self.u_max = float(config.scenario.defender_max_accel)
        self.decisions = torch.zeros(batch_size, dtype=torch.int64)
        self._started = False
        self._readouts: dict[str, Readout] = {}

    @property
    def started(self) -> bool:
        return self._started

    @property
    def state(self) -> SimState:
        return self.sim.state

    def active(self, state: SimState | None = None) -> torch.Tensor:
        return _active(self.mode, self.sim.state if state is None else state)

    def readout(self, view: str = "defenders") -> Readout:
        """The :class:`Readout` of this configuration with observation ``view`` (cached)."""
        r = self._readouts.get(view)
        if r is None:
            if view not in ("defenders", "global", "critic", "none"):
                raise ValueError(f"view must be 'defenders', 'global', 'critic' or 'none', got {view!r}")
            cfg = self.config
            r = self._readouts[view] = Readout(self.mode, cfg.shaping_attackers, cfg.shaping_defenders, cfg.obs, view,
                                               cfg.reward, cfg.expected_kills)
        return r

    def reset(self, seed: int | Sequence[int] | None = None, env_ids: torch.Tensor | None = None) -> SimState:
        st = self.sim.reset(seed, env_ids=env_ids)
        if env_ids is None:
            self.decisions.zero_()
        else:
            self.decisions[env_ids] = 0
        self._started = True
        return st

    def _decide_expected_kills(self, u: torch.Tensor, n: int, view: str) -> tuple[SimState, tuple[torch.Tensor, ...]]:
        """``n`` physics steps with the held ``u``, adding ``shaping_attackers`` times the expected
        attackers destroyed in each (``sum_i alive_i (1 - r_i)``, r_i = exp(log_att_i) of the step)."""
        sim = self.sim
        before = sim.state
        kills = torch.zeros(sim.batch_size, dtype=torch.float64, device=before.hvu_q.device)
        for _ in range(n):
            st, ev = sim.state, sim.evaluation
            kills = kills + (-torch.expm1(ev.log_att.double()) * st.attacker_alive.double()).sum(-1)
            sim.step(u)
        out = list(self.readout(view)(before, sim.state))
        out[0] = out[0] + self.config.shaping_attackers * kills
        return sim.state, tuple(out)

    def decide(self, a: torch.Tensor, view: str = "defenders") -> DecisionResult:
        """One decision for all engagements.

        Args:
            a: (B, M, 3) finite normalised actions (already validated by the face); clipped to
                [-1, 1], scaled by u_max; ignored for inactive defenders.
            view: the observation the result carries (see :class:`Readout`).
        """
        if not self._started:
            raise RuntimeError("step() before reset(): call reset() first")
        before = self.sim.state
        step = before.step
        hi, lo = int(step.max()), int(step.min())
        reach = self.sim.n_steps - hi  # steps left to the engagement nearest t_final
        n = min(self.config.action_repeat, reach)
        if n <= 0:
            raise RuntimeError("the episode has ended (t_final reached): call reset() first")
        if hi != lo and min(self.config.action_repeat, self.sim.n_steps - lo) != n:
            raise RuntimeError(
                "engagements of the batch need different numbers of physics steps in this decision; "
                "t_final must be a multiple of action_repeat * dt for a batch"
            )
        active_before = self.active(before)
        u = a.to(dtype=self.sim.dtype, device=self.sim.device).clamp(-1.0, 1.0) * self.u_max
        if self.mode in ("P0", "P3"):
            u = u * active_before[..., None].to(u.dtype)
        # compiled: one function per configuration; a short last decision (n < action_repeat) runs
        # eagerly instead of compiling a second one. Eager: exactly n sim.step(u)
        compiled = self.config.compile and n == self.config.action_repeat
        if self.config.expected_kills:  # every physics step's factors: eagerly, step by step
            after, (reward, terminated, active_after, summ, obs) = self._decide_expected_kills(u, n, view)
        else:
            after, (reward, terminated, active_after, summ, obs) = self.sim.decide(
                u, n, self.readout(view), compiled=compiled)
        self.decisions += 1
        terminated = terminated.cpu()
        truncated = after.step.cpu() >= self.sim.n_steps
        if self.config.max_cycles is not None:
            truncated = truncated | (self.decisions >= self.config.max_cycles)
        truncated = truncated & ~terminated
        active_before, active_after = active_before.cpu(), active_after.cpu()
        return DecisionResult(
            before=before,
            after=after,
            reward=reward.cpu(),
            terminated=terminated,
            truncated=truncated,
            active_before=active_before,
            active_after=active_after,
            died=active_before & ~active_after,
            summary=summ.cpu(),
            observation=obs,
        )
