"""HVU defense: M defenders protect a high-value unit against a swarm of N attackers.

=====================  =================================================================
Import                 ``from swarm_env import hvu_defense_v0``
Registered id          ``pettingzoo.make("parallel", "swarm_env/HVUDefense-v0")``
Actions                continuous
Parallel API           yes (native); AEC view through ``parallel_to_aec``
Agents                 ``agents = ["defender_0", ..., "defender_{M-1}"]``
Number of agents       M (``n_defenders``: 5 in small_20v5, 25 in paper_100v25, 50 in paper_50v50)
Action shape           (3,)
Action values          Box(-1, 1, (3,), float32), times ``defender_max_accel`` (u_max)
Observation shape      (9 + 8 * (k_attackers + k_defenders),) = (105,) by default
Observation values     Box: positions and velocities in [-obs_clip, obs_clip], Q and flags in [0, 1]
State shape            (2 + 8 * (N + M),)
Decision step          ``action_repeat`` physics steps (default 10 = 0.5 s); 120 decisions to t_f = 60 s
=====================  =================================================================

Description
-----------
The engagement model of MODEL.md (batched simulator :class:`swarm_env.Simulator` with B = 1):
a swarm of attackers, driven by cohesion, repulsion from the defenders and a pull towards the
HVU, fires at the HVU and the defenders; the defenders (3-D double integrators, the learning
agents) fire at the attackers. Survival probabilities Q fall through attrition. Four modes:
P1 (decoupled), P2 (weighted forces), P3 (threshold 0.5) and P0 (stochastic removal, Monte
Carlo; the Q are alive flags).

Observation
-----------
Per defender, a float32 vector (:mod:`swarm_env.envs.observations`), scaled to order one
(positions by ``pos_scale = max(attacker_distance, defender_radius, 1)``, velocities by the
attackers' terminal speed ``max(k_leader / damping, 1)``, both clipped to ``[-obs_clip, obs_clip]``):

======================  ==================  ==============================================
index                   name                content
======================  ==================  ==============================================
0:3                     own_pos             own position - HVU position
3:6                     own_vel             own velocity
6                       own_q               own Q (P0: alive flag)
7                       hvu_q               HVU Q_0
8                       time_left           (t_f - t) / t_f
9 : 9 + 8 k_a           attackers           k_a nearest living attackers, nearest first:
                                            relative position (3), relative velocity (3),
                                            Q, presence flag; zero padded (presence 0)
9 + 8 k_a : end         defenders           k_d nearest other living defenders, same layout
======================  ==================  ==============================================

``state()`` returns the global state: HVU Q, time left, then every attacker and defender as
(position - HVU, velocity, Q, alive flag), scaled the same way.

Action
------
Box(-1, 1, (3,)): the defender's acceleration divided by u_max, held for ``action_repeat``
physics steps. Out-of-bound values are clipped to [-1, 1] (not an error); NaN or infinite values,
a wrong shape, missing or unknown agents raise ``ValueError`` naming the agent, and leave the
simulator untouched. Actions of destroyed (P0) or dropped (P3) defenders, which have left
``agents``, are ignored, as PettingZoo's own ``aec_to_parallel`` wrapper does (TorchRL's
``PettingZooWrapper(use_mask=True)``, BenchMARL and AgileRL send them on the step after a death);
``strict=True`` makes them a ``ValueError``.

Rewards
-------
One team reward, the same for every agent: ``r = Q_0(after) - Q_0(before)`` per decision, so the
undiscounted episode sum is ``-(1 - Q_0(t_f))`` (minus the probability that the HVU is
destroyed; in P0 -1 when it is destroyed, else 0); with ``reward="log_survival"`` the HVU's term is
``log Q_0(after) - log Q_0(before)`` instead (in P0: of the HVU's conditional survival along the
realised path, no coin flip; ``"conditional_survival"`` its change, whose episode sum is unbiased for
P0 survival minus 1: :mod:`swarm_env.envs.episode`). Optional shaping:
``+ shaping_attackers * (decrease of sum of attacker Q) - shaping_defenders * (decrease of sum of
defender Q)`` (default weights 0).

Starting State
--------------
The seeded layout of the scenario: attackers at rest in a cube of side ``attacker_spread``
centred ``attacker_distance`` from the HVU along ``attacker_direction``; defenders at rest on a
sphere cap of radius ``defender_radius`` facing the swarm. All Q = 1. ``reset(seed=s)`` gives the
same layout and P0 draws as engagement ``i`` of a VecEnv seeded ``s - i``.

Episode End
-----------
* P0: a destroyed defender is terminated and leaves ``agents``; the HVU destroyed, or every
  attacker destroyed, terminates all.
* P3: a defender whose Q drops below the threshold terminates; every attacker dropped
  terminates all.
* P1, P2: agents never leave.
* Truncation of all remaining agents at t_f (and after ``max_cycles`` decisions, if given).
  When t_f is not a multiple of the decision, the last decision takes only the remaining steps.
* A ``step`` after the end (``agents`` empty) changes nothing and returns five empty dicts, as
  PettingZoo's ``aec_to_parallel`` wrapper does (SuperSuit's ``black_death_v3`` takes such a
  step); ``strict=True`` makes it a ``RuntimeError``. ``reset()`` starts the next episode.

``infos[agent]`` carries ``hvu_q``, ``hvu_alive``, ``attackers_alive``, ``defenders_alive``,
``attackers_q_sum``, ``defenders_q_sum`` and ``t``.

Arguments
---------
``parallel_env(scenario="small_20v5", mode=None, render_mode=None, strict=False, keep_dead=False,
action_repeat=None, k_attackers=8, k_defenders=4, shaping_attackers=0.0, shaping_defenders=0.0,
max_cycles=None, obs_clip=10.0, device="cpu", dtype=torch.float32, compile=None, reward="survival",
**overrides)``

* ``scenario``: name (``small_20v5``, ``paper_100v25``, ``paper_50v50``), YAML path, mapping or Scenario.
* ``mode``: "P0" ... "P3" (default the scenario's).
* ``render_mode``: None, "rgb_array" (``render()`` returns an (H, W, 3) uint8 frame) or "human";
  ``metadata["render_fps"]`` is the decision rate ``1 / (action_repeat * dt)`` (one frame per
  decision, rounded; 2 by default, the class's value).
* ``strict``: reject actions of departed agents (``ValueError``) and a step after the end
  (``RuntimeError``) instead of ignoring them. Default False.
* ``keep_dead``: keep destroyed (P0) and dropped (P3) defenders in ``agents`` until the episode ends,
  with zero observations and the team reward, their actions dropped (the environment inside
  :class:`swarm_env.envs.wrappers.KeepDeadDefenders`), for learners with a fixed set of agents per
  episode (skrl's IPPO / MAPPO, AgileRL). Default False: the dead leave ``agents`` (PettingZoo's rule).
* ``action_repeat``: physics steps per decision (default ``round(0.5 / dt)``).
* ``k_attackers``, ``k_defenders``: observation sizes.
* ``shaping_attackers``, ``shaping_defenders``: reward weights.
* ``reward``: "survival" (the HVU's term is the change of Q_0), "log_survival" (the change of
  log Q_0, whose episode sum is log Q_0(t_f); in P0 of the HVU's conditional survival along the path)
  or "conditional_survival" (P0: the change of that conditional survival).
* ``max_cycles``: truncate after this many decisions.
* ``obs_clip``: scaled positions and velocities are clipped to +-obs_clip.
* ``device``, ``dtype``: of the simulator (torch device, float32 or float64).
* ``compile``: run each decision compiled (``Simulator.decide`` with ``compiled=True``): the
  ``action_repeat`` physics steps and the readout of the new state (observations, reward,
  termination, infos; :class:`swarm_env.envs.episode.Readout`) as one ahead-of-time package. On by
  default (None: True unless the environment variable ``SWARM_NO_COMPILE`` is set); ``compile=False``
  runs eagerly. Several times faster per step at B = 1 (docs/performance.md), the same results to
  float rounding (not bit for bit: inductor fuses and reorders float operations; about 1e-6 relative
  per decision in float32). The first ``step`` never waits for the compiler: with the package of the
  configuration in the cache (``$TORCHINDUCTOR_CACHE_DIR``, else ``~/.cache/swarm_env/torchinductor``,
  folder ``aot``) it is loaded in milliseconds; without, the environment steps eagerly, builds the
  package in a background process (minutes on CPU, once per configuration, logged once on the
  ``swarm_env`` logger) and switches to it when it is ready. ``swarm warmup`` builds packages ahead
  (then every decision runs compiled); ``SWARM_COMPILE_WAIT=1`` makes the first ``step`` wait for the
  build instead. Falls back to eager with one notice if the build fails or no C++ compiler is found.
* ``**overrides``: any Scenario field (``t_final=5``, ``n_attackers=10``, ...); an unknown keyword
  raises ``TypeError`` in Python's wording ("got an unexpected keyword argument 'frameskip'",
  which TorchRL's ``GymEnv`` relies on) with the known ones.

Version History
---------------
* v0: initial release.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseWrapper, parallel_to_aec, wrappers

from ..validation import as_real_array, check_options, check_seed, is_real_array, plain
from ..viz.render import EnvRendering
from .episode import DECISION_SECONDS, summary, summary_dict
from .observations import defender_observations, global_state

__all__ = ["CheckActionWrapper", "check_agent_action", "env", "parallel_env", "raw_env"]


def check_agent_action(agent: str, action: Any) -> np.ndarray:
    """One agent's action as a float64 (3,) array; ValueError naming the agent if unusable."""
    a = as_real_array(action, f"action of {agent!r}")
    if a.shape != (3,):
        raise ValueError(f"action of {agent!r}: expected shape (3,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action of {agent!r} contains NaN or infinite values: {a.tolist()}")
    return a


class raw_env(EnvRendering, ParallelEnv):
    """The native parallel environment (see the module docstring for the full description)."""

    # render_fps: the default decision rate; an instance sets its own (1 / (action_repeat * dt))
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "name": "hvu_defense_v0", "is_parallelizable": True,
                                          "render_fps": round(1 / DECISION_SECONDS)}

    def __init__(self, render_mode: str | None = None, strict: bool = False, **kwargs: Any) -> None:
        if not isinstance(strict, bool):
            raise TypeError(f"strict must be True or False, got {strict!r}")
        self._init_single(render_mode, kwargs)
        self.strict = strict
        self.possible_agents = [f"defender_{k}" for k in range(self.scenario.n_defenders)]
        self.agents: list[str] = []
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        spec = self.config.obs
        obs_space = spec.observation_space()
        act_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        # one cached object per agent (the API test checks identity)
        self.observation_spaces = {a: obs_space if k == 0 else spec.observation_space() for k, a in enumerate(self.possible_agents)}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (3,), dtype=np.float32) if k else act_space
                              for k, a in enumerate(self.possible_agents)}
        self.state_space = spec.state_space()
        self.max_cycles = self.config.max_cycles
        self._episode_over = False

    # -- spaces -------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # -- helpers ------------------------------------------------------------------------------
    def _observations(self, agents: list[str], obs: torch.Tensor | None = None) -> dict[str, np.ndarray]:
        """Per-agent observations (fresh arrays); ``obs`` is the (1, M, obs_dim) readout when at hand."""
        if obs is None:
            obs = defender_observations(self._core.state, self.config.obs)
        rows = obs[0].to(torch.float32).cpu().numpy()
        return {a: rows[self._index[a]].copy() for a in agents}

    def _infos(self, agents: list[str], summ: torch.Tensor | None = None) -> dict[str, dict]:
        row = (summary(self._core.state) if summ is None else summ)[0].tolist()
        return {a: summary_dict(row) for a in agents}

    def _actions(self, actions: dict[str, Any]) -> torch.Tensor:
        """The (1, M, 3) float64 action tensor of the active agents; ValueError naming any bad one."""
        u = np.zeros((1, len(self.possible_agents), 3), dtype=np.float64)
        index = self._index
        try:  # fast path: every action a real numeric length-3 sequence (no cast from complex, str, bool)
            for a in self.agents:
                act = plain(actions[a])  # a torch tensor (one that requires grad too) as its values
                if not is_real_array(act):
                    raise TypeError
                u[0, index[a]] = act
            ok = bool(np.isfinite(u).all())
        except (TypeError, ValueError):
            ok = False
        if not ok or any(np.shape(actions[a]) != (3,) for a in self.agents):
            for a in self.agents:  # find the first bad one and name it
                u[0, index[a]] = check_agent_action(a, actions[a])
        return torch.from_numpy(u)

    # -- API ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode; ``seed`` reseeds (layout and P0 draws), None continues the stream.

        ``options`` is accepted for API compatibility and not used.
        """
        seed, _ = check_seed(seed), check_options(options)
        self._core.reset(None if seed is None else [int(seed)])
        self.agents = self.possible_agents[:]
        self._episode_over = False
        obs, infos = self._observations(self.agents), self._infos(self.agents)
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self._core.started:
            raise RuntimeError("step() before reset(): call reset() first")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict from agent name to action, got {type(actions).__name__}")
        over = self._episode_over or not self.agents
        if over and self.strict:
            raise RuntimeError("step() after the episode ended: call reset() to start a new one (strict=True)")
        live = set(self.agents)
        missing = [a for a in self.agents if a not in actions]
        other = [a for a in actions if a not in self._index]
        gone = [a for a in actions if a in self._index and a not in live] if self.strict else []
        if missing or other or gone:
            parts = []
            if missing:
                parts.append(f"missing actions for {missing}")
            if other:
                parts.append(f"unknown agents {other}")
            if gone:
                parts.append(f"agents no longer active {gone} (strict=True; the default ignores their actions)")
            raise ValueError("; ".join(parts) + f" (active agents: {self.agents})")
        if over:  # PettingZoo's convention (aec_to_parallel): nothing happens, nothing to report
            return {}, {}, {}, {}, {}
        u = self._actions(actions)  # reads the active agents' actions only
        if self.max_cycles != self._core.config.max_cycles:  # set as an attribute (parallel_api_test does)
            self._core.config = replace(self._core.config, max_cycles=self.max_cycles)
        res = self._core.decide(u)
        acting = self.agents
        obs = self._observations(acting, res.observation)
        reward = float(res.reward[0])
        rewards = dict.fromkeys(acting, reward)
        term_all, trunc_all = bool(res.terminated[0]), bool(res.truncated[0])
        died = res.died[0].tolist()
        terminations = {a: term_all or died[self._index[a]] for a in acting}
        truncations = {a: trunc_all and not terminations[a] for a in acting}
        infos = self._infos(acting, res.summary)
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        if not self.agents:
            self._episode_over = True
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The global state (see the module docstring), float32."""
        if not self._core.started:
            raise RuntimeError("state() before reset(): call reset() first")
        return global_state(self._core.state, self.config.obs)[0].to(torch.float32).cpu().numpy().copy()

    @property
    def simulator(self):
        """The underlying :class:`swarm_env.Simulator` (batch size 1)."""
        return self._core.sim

    def __str__(self) -> str:
        return "hvu_defense_v0"


def parallel_env(*, keep_dead: bool = False, **kwargs: Any):
    """The native ParallelEnv (keyword arguments: see the module docstring).

    ``keep_dead=True``: destroyed (P0) or dropped (P3) defenders stay in ``agents`` until the episode
    ends, observing zeros with the team reward, their actions dropped (:class:`swarm_env.envs.wrappers.KeepDeadDefenders`
    around the environment): for learners that assume a fixed set of agents per episode (skrl's IPPO /
    MAPPO, AgileRL; docs/rl-libraries.md).
    """
    if not isinstance(keep_dead, bool):
        raise TypeError(f"keep_dead must be True or False, got {keep_dead!r}")
    env = raw_env(**kwargs)
    if keep_dead:
        from .wrappers import KeepDeadDefenders

        return KeepDeadDefenders(env)
    return env


class CheckActionWrapper(BaseWrapper):
    """AEC wrapper: a NaN, infinite or wrongly shaped action raises ``ValueError`` naming the agent.

    (PettingZoo's ``ClipOutOfBoundsWrapper`` raises a bare ``Exception`` or ``AssertionError``
    there; this check runs first.)
    """

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if action is not None or not (self.terminations.get(agent) or self.truncations.get(agent)):
            action = check_agent_action(agent, action).astype(np.float32)
        super().step(action)


def env(**kwargs: Any):
    """The AEC view: ``parallel_to_aec`` of the ParallelEnv (``keep_dead`` as in :func:`parallel_env`),
    with the usual wrappers.

    ``CheckActionWrapper`` rejects NaN / infinite / misshapen actions with ``ValueError``,
    ``ClipOutOfBoundsWrapper`` clips out-of-bound actions (with a warning) and
    ``OrderEnforcingWrapper`` raises on use before ``reset``.
    """
    aec = parallel_to_aec(parallel_env(**kwargs))
    aec = wrappers.ClipOutOfBoundsWrapper(aec)
    aec = CheckActionWrapper(aec)
    return wrappers.OrderEnforcingWrapper(aec)
