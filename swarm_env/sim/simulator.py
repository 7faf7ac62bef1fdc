"""The batched engagement simulator: B engagements of MODEL.md at once, in torch.

Example::

    >>> import torch
    >>> from swarm_env import Simulator, load_scenario
    >>> sim = Simulator(load_scenario("small_20v5", mode="P0"), batch_size=64, seed=0)
    >>> state = sim.reset()
    >>> state = sim.step(torch.zeros(64, 5, 3))          # defender accelerations
    >>> hist = sim.rollout()                             # on to t_final, stationary defenders
    >>> hist.hvu_q[-1].mean()                            # fraction of realisations where the HVU lives

The mode rules and the integrator are :mod:`swarm_env.sim.physics` (pure functions of the state);
the simulator holds the state of the batch, its seeds and the cached pair evaluation, and applies
them.

Readings of MODEL.md taken here (also in the README):

* Dead (P0) and dropped (P3) agents keep their position and have zero velocity from the time
  they die ("dead defenders stop").
* In P3 the HVU's ``hvu_alive`` is the threshold indicator, but its Q is *not* frozen below
  0.5: the HVU never acts, moves or fires, and freezing its Q would cap the objective
  1 - Q_0(t_f) at 0.5. Attackers and defenders follow the threshold rule exactly.
* Randomness is counter based (:mod:`swarm_env.sim.rng`): engagement b's layout and P0 draws depend
  only on its own seed, so batches are equal to single runs and comparisons are paired.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import fields

import torch

from ..validation import check_ids, check_seeds
from . import compilation, kernels, physics, rng
from .compilation import decision_compile_seconds, reset_compiled_decisions
from .kernels import Evaluation, NeighborLists, native_step, resolve_interaction
from .model import LOG_ZERO, Params
from .scenario import Scenario, load_scenario
from .state import Rollout, SimState

__all__ = [
    "Controller", "NonFiniteStateError", "Rollout", "SimState", "Simulator", "decision_compile_seconds",
    "initial_layout", "layout_set", "reset_compiled_decisions",
]

Controller = Callable[["SimState"], torch.Tensor]
"""Anything that maps the batched state to defender accelerations (B, M, 3).

A controller with the attribute ``open_loop = True`` instead returns the prescribed defender
positions at t_{k+1} (B, M, 3) (for example a Bernstein trajectory); ``rollout`` then steps with
``step(defender_pos=...)``. A controller may define ``reset(sim)``: ``rollout`` calls it after
resetting the simulator, and evaluation code calls it after every reset.
"""


class Simulator:
    """B engagements of one scenario, stepped together.

    Args:
        scenario: a :class:`Scenario`, or a name / path / dict for :func:`load_scenario`.
        batch_size: number of engagements B.
        seed: int (engagement b is keyed by ``(seed, b)``), a sequence of B ints (engagement b is
            keyed by ``(seed[b], 0)``, so ``Simulator(sc, 1, seed=s)`` equals engagement b of a
            batch seeded ``[..., s, ...]``), or None for OS entropy. Never touches the global RNGs.
        device: torch device.
        dtype: float dtype of the state (float32 default, float64 for references).
        mode: overrides ``scenario.mode``.

    The integrator is velocity Verlet with exactly one pairwise evaluation per step: the
    evaluation of the configuration at t_{k+1} (forces and attrition factors) is kept and used
    as step k+1's evaluation at t_k.
    """

    def __init__(
        self,
        scenario: Scenario | str | dict,
        batch_size: int = 1,
        seed: int | Sequence[int] | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        mode: str | None = None,
    ) -> None:
        sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
        if mode is not None:
            sc = sc.replace(mode=mode)
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.scenario = sc
        self.mode = sc.mode
        self.batch_size = batch_size
        self.device = torch.device(device)
        self.dtype = dtype
        self.params = Params.from_scenario(sc)
        self.n_attackers = sc.n_attackers
        self.n_defenders = sc.n_defenders
        self.n_steps = sc.n_steps
        self.dt = sc.dt
        self._keys = torch.zeros(batch_size, dtype=torch.int64, device=self.device)
        self._episode = torch.full((batch_size,), -1, dtype=torch.int64, device=self.device)
        self._set_keys(seed if seed is not None else rng.fresh_seed(), torch.arange(batch_size))
        self._state: SimState | None = None
        self._eval: Evaluation | None = None
        self._layout_cache: dict[str, torch.Tensor] = {}
        # pair path (scenario.interaction): "all_pairs", "neighbor", or for a large swarm under "auto"
        # "auto" (the path of less estimated work, chosen per configuration: interaction_path())
        self.interaction = resolve_interaction(sc.interaction, sc.n_attackers + sc.n_defenders,
                                               torch.empty(0, dtype=self.dtype, device=self.device))
        self._neighbors = NeighborLists(sc.neighbor_skin) if self.interaction in ("neighbor", "auto") else None
        # step_many(compiled=None) default: the compiled decision function (see step_many)
        self.compile_step_many = False

    # -- seeding ------------------------------------------------------------------------------
    def _set_keys(self, seed: int | Sequence[int], ids: torch.Tensor) -> None:
        ids_list = ids.tolist()
        seed = check_seeds(seed, len(ids_list))
        if isinstance(seed, int):
            keys = [rng.engagement_key(seed, i) for i in ids_list]
        else:
            keys = [rng.engagement_key(s, 0) for s in seed]
        self._keys[ids.to(self.device)] = torch.tensor(keys, dtype=torch.int64, device=self.device)
        self._episode[ids.to(self.device)] = -1

    # -- public state -------------------------------------------------------------------------
    @property
    def state(self) -> SimState:
        if self._state is None:
            raise RuntimeError("Simulator.state before reset(): call reset() first")
        return self._state

    @property
    def evaluation(self) -> Evaluation:
        """The cached pair evaluation of the current state: F_k and the log survival factors of
        the next step (read-only; the environments' expected-kill shaping reads ``log_att``)."""
        if self._state is None:
            raise RuntimeError("Simulator.evaluation before reset(): call reset() first")
        return self._eval

    def set_state(self, state: SimState) -> None:
        """Continue from ``state`` (e.g. one saved earlier): branch Monte Carlo runs, re-run a window.

        The cached pairwise evaluation is recomputed from it. Every field must have this simulator's
        shape, dtype and device (a ValueError names the first that does not; nothing is broadcast)
        and the positions and velocities must be finite and within range.
        """
        if not isinstance(state, SimState):
            raise TypeError(f"state must be a SimState, got {type(state).__name__}")
        b, n, m = self.batch_size, self.n_attackers, self.n_defenders
        want = {"t": ((b,), self.dtype), "step": ((b,), torch.int64), "attacker_pos": ((b, n, 3), self.dtype),
                "attacker_vel": ((b, n, 3), self.dtype), "attacker_q": ((b, n), self.dtype),
                "attacker_alive": ((b, n), torch.bool), "defender_pos": ((b, m, 3), self.dtype),
                "defender_vel": ((b, m, 3), self.dtype), "defender_q": ((b, m), self.dtype),
                "defender_alive": ((b, m), torch.bool), "hvu_pos": ((b, 3), self.dtype), "hvu_q": ((b,), self.dtype),
                "hvu_alive": ((b,), torch.bool), "hvu_log_q": ((b,), self.dtype)}
        for name, (shape, dtype) in want.items():
            v = getattr(state, name)
            if not isinstance(v, torch.Tensor):
                raise TypeError(f"state.{name} must be a tensor, got {type(v).__name__}")
            if tuple(v.shape) != shape or v.dtype != dtype or v.device != self.device:
                raise ValueError(f"state.{name}: expected shape {shape}, {dtype} on {self.device} (this simulator's "
                                 f"batch {b}, {n} attackers, {m} defenders), got {tuple(v.shape)}, {v.dtype} on {v.device}")
        for name in ("attacker_pos", "attacker_vel", "defender_pos", "defender_vel", "hvu_pos"):
            _check_values(f"state.{name}", getattr(state, name))
        self._state = state
        self._eval = self._evaluate(state)

    @property
    def done(self) -> torch.Tensor:
        """(B,) bool: the engagement has reached t_final."""
        return self.state.step >= self.n_steps

    # -- mode rules ---------------------------------------------------------------------------
    def _weights(self, st: SimState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Force weights c and shooter weights e of attackers and defenders (MODEL.md table)."""
        return physics.weights(self.mode, st, self.dtype)

    def _evaluate(self, st: SimState) -> Evaluation:
        sc = self.scenario
        return physics.evaluate_state(self.params, self.mode, st, interaction=self.interaction,
                                      kernel_tolerance=sc.kernel_tolerance, compile=sc.compile_kernel,
                                      neighbor_cache=self._neighbors, skin=sc.neighbor_skin)

    def interaction_path(self, state: SimState | None = None) -> str:
        """The pair path ("all_pairs" or "neighbor") that evaluates ``state`` (default: the current one)."""
        if self.interaction != "auto":
            return self.interaction
        st = self.state if state is None else state
        return kernels.auto_path(self.params, st.attacker_pos, st.defender_pos, self.scenario.kernel_tolerance,
                                 self.scenario.neighbor_skin)

    # -- reset --------------------------------------------------------------------------------
    def _broadcast(self, name: str, value, shape: tuple[int, ...]) -> torch.Tensor:
        v = torch.as_tensor(value, dtype=self.dtype, device=self.device)
        if v.shape == shape[1:]:
            v = v.expand(shape)
        if v.shape != shape:
            raise ValueError(f"{name}: expected shape {tuple(shape)} or {tuple(shape[1:])}, got {tuple(v.shape)}")
        _check_values(name, v)
        return v

    def _layout(self, ids: torch.Tensor, hvu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Seeded initial layout (MODEL.md, Default scenarios) for engagements ``ids``."""
        sc = self.scenario
        k = len(ids)
        keys, ep = self._keys[ids], self._episode[ids]
        axis = torch.tensor(sc.attacker_direction, dtype=torch.float64)
        axis = axis / axis.norm()
        # orthonormal basis around the axis
        helper = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        if abs(float(axis @ helper)) > 0.9:
            helper = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        e1 = torch.linalg.cross(axis, helper)
        e1 = e1 / e1.norm()
        e2 = torch.linalg.cross(axis, e1)
        axis, e1, e2 = (v.to(self.dtype).to(self.device) for v in (axis, e1, e2))
        n, m = self.n_attackers, self.n_defenders
        u = rng.uniform(keys, ep, rng.STREAM_ATTACKER_LAYOUT, 0, 3 * n, torch.float64).to(self.dtype).view(k, n, 3)
        centre = hvu + sc.attacker_distance * axis
        att = centre[:, None, :] + (u - 0.5) * sc.attacker_spread
        u = rng.uniform(keys, ep, rng.STREAM_DEFENDER_LAYOUT, 0, 2 * m, torch.float64).to(self.dtype).view(k, m, 2)
        cos_max = math.cos(math.radians(sc.defender_cap_angle))
        cos_t = 1.0 - u[..., 0] * (1.0 - cos_max)  # uniform on the cap
        sin_t = (1.0 - cos_t * cos_t).clamp(min=0.0).sqrt()
        phi = 2.0 * math.pi * u[..., 1]
        dirs = (cos_t[..., None] * axis + sin_t[..., None] * (torch.cos(phi)[..., None] * e1 + torch.sin(phi)[..., None] * e2))
        dfd = hvu[:, None, :] + sc.defender_radius * dirs
        return att, dfd

    def reset(
        self,
        seed: int | Sequence[int] | None = None,
        *,
        env_ids: torch.Tensor | Sequence[int] | None = None,
        attacker_pos=None,
        attacker_vel=None,
        defender_pos=None,
        defender_vel=None,
        hvu_pos=None,
    ) -> SimState:
        """Start new engagements; returns the (whole batch's) state.

        Args:
            seed: reseed (int or one int per reset engagement); None continues each engagement's
                stream with a new episode (a new layout and new P0 draws).
            env_ids: reset only these engagements (the others keep their state); default all.
            attacker_pos, attacker_vel: (K, N, 3) or (N, 3) broadcast, K the number reset.
            defender_pos, defender_vel: (K, M, 3) or (M, 3). hvu_pos: (K, 3) or (3,).
            Explicit values override the seeded layout (the default HVU is ``scenario.hvu_pos``).
        """
        b = self.batch_size
        ids = torch.arange(b) if env_ids is None else torch.tensor(check_ids(env_ids, b), dtype=torch.int64)
        if seed is not None:
            self._set_keys(seed, ids)
        dev_ids = ids.to(self.device)
        self._episode[dev_ids] += 1
        k, n, m = len(ids), self.n_attackers, self.n_defenders
        hvu = (self._broadcast("hvu_pos", hvu_pos, (k, 3)) if hvu_pos is not None
               else torch.tensor(self.scenario.hvu_pos, dtype=self.dtype, device=self.device).expand(k, 3))
        att, dfd = self._layout(dev_ids, hvu)
        if attacker_pos is not None:
            att = self._broadcast("attacker_pos", attacker_pos, (k, n, 3))
        if defender_pos is not None:
            dfd = self._broadcast("defender_pos", defender_pos, (k, m, 3))
        zeros = torch.zeros((), dtype=self.dtype, device=self.device)
        av = self._broadcast("attacker_vel", attacker_vel, (k, n, 3)) if attacker_vel is not None else zeros.expand(k, n, 3)
        dv = self._broadcast("defender_vel", defender_vel, (k, m, 3)) if defender_vel is not None else zeros.expand(k, m, 3)
        opts = dict(dtype=self.dtype, device=self.device)
        fresh = SimState(
            t=torch.zeros(k, **opts),
            step=torch.zeros(k, dtype=torch.int64, device=self.device),
            attacker_pos=att.clone(),
            attacker_vel=av.clone(),
            attacker_q=torch.ones(k, n, **opts),
            attacker_alive=torch.ones(k, n, dtype=torch.bool, device=self.device),
            defender_pos=dfd.clone(),
            defender_vel=dv.clone(),
            defender_q=torch.ones(k, m, **opts),
            defender_alive=torch.ones(k, m, dtype=torch.bool, device=self.device),
            hvu_pos=hvu.clone(),
            hvu_q=torch.ones(k, **opts),
            hvu_alive=torch.ones(k, dtype=torch.bool, device=self.device),
            hvu_log_q=torch.zeros(k, **opts),
        )
        fresh_eval = self._evaluate(fresh)
        if env_ids is None or self._state is None:
            if env_ids is not None and k != b:
                raise RuntimeError("the first reset() must reset every engagement (env_ids=None)")
            self._state, self._eval = fresh, fresh_eval
        else:
            self._state = _scatter(self._state, dev_ids, fresh)
            self._eval = _scatter(self._eval, dev_ids, fresh_eval)
        return self._state

    # -- step ---------------------------------------------------------------------------------
    def _check_input(self, name: str, value, shape: tuple[int, ...]) -> torch.Tensor:
        v = torch.as_tensor(value, device=self.device)
        if not v.is_floating_point():
            v = v.to(self.dtype)
        if v.dtype != self.dtype:
            v = v.to(self.dtype)
        if v.shape != shape:
            raise ValueError(f"{name}: expected shape {shape} (batch, defenders, 3), got {tuple(v.shape)}")
        bad = ~torch.isfinite(v)
        if bad.any():
            b_i, k_i = (int(i) for i in bad.nonzero()[0][:2])
            raise ValueError(f"{name}: NaN or infinite value for defender {k_i} of engagement {b_i}")
        return v

    def step(self, u=None, *, defender_pos=None, defender_vel=None) -> SimState:
        """Advance every engagement by one physics step dt.

        Args:
            u: (B, M, 3) defender accelerations, clipped componentwise to +-u_max; None is zero.
            defender_pos: instead of ``u``, the prescribed defender positions at t_{k+1}
                (open loop, e.g. a Bernstein trajectory); ``defender_vel`` optionally their
                velocities (default: the finite difference over the step).

        Raises:
            RuntimeError: before reset, or when an engagement has already reached t_final.
            ValueError: wrong shape, NaN or infinite input; the state is left untouched.
        """
        st = self.state
        if bool((st.step >= self.n_steps).any()):
            done = (st.step >= self.n_steps).nonzero().flatten().tolist()
            raise RuntimeError(
                f"engagement(s) {done[:10]} already reached t_final = {self.scenario.t_final}; "
                "reset them (reset() or reset(env_ids=...)) before stepping again"
            )
        shape = (self.batch_size, self.n_defenders, 3)
        if u is not None and defender_pos is not None:
            raise ValueError("give either u (accelerations) or defender_pos (prescribed positions), not both")
        if defender_pos is not None:
            defender_pos = self._check_input("defender_pos", defender_pos, shape)
            if defender_vel is not None:
                defender_vel = self._check_input("defender_vel", defender_vel, shape)
        elif u is not None:
            u = self._check_input("u", u, shape)
        if self._native_step():  # the same step in one native call (kernels/native_step.py)
            nxt, ev, _ = self._native_advance(st, self._eval, u=u, s_seq=None if defender_pos is None else defender_pos[None],
                                              w_seq=None if defender_vel is None else defender_vel[None])
        else:
            nxt, ev = self._advance(st, self._eval, u, defender_pos, defender_vel)
        _check_finite(self, nxt)  # before it is kept: a state that overflowed is never the current one
        self._state, self._eval = nxt, ev
        return self._state

    def _advance(self, st: SimState, ev: Evaluation, u, s_next, w_next) -> tuple[SimState, Evaluation]:
        return physics.advance(self.params, self.mode, st, ev, u, s_next, w_next, keys=self._keys,
                               episode=self._episode, evaluate=self._evaluate)

    def _native_step(self, log_hazard: bool = False) -> bool:
        """Whether this simulator steps through the fused native step (:mod:`.kernels.native_step`):
        the same model as :func:`physics.advance`, n steps and their gradient per C call."""
        st = self._state
        if st is not None and st.hvu_pos.requires_grad:  # the HVU's position is not differentiated there
            return False
        return native_step.usable(self.params, self.mode, self.dtype, self.device, interaction=self.interaction,
                                  compile_kernel=self.scenario.compile_kernel, log_hazard=log_hazard)

    def _native_advance(self, st: SimState, ev: Evaluation, **kw):
        """n steps by :func:`.kernels.native_step.advance` (keywords: n, u, s_seq, w_seq, log_hazard, record)."""
        return native_step.advance(self.params, self.mode, st, ev, keys=self._keys, episode=self._episode, **kw)

    # -- many steps with a held control (one decision) ----------------------------------------
    def step_many(self, u=None, n: int = 1, *, compiled: bool | None = None) -> SimState:
        """Advance every engagement by ``n`` physics steps with the same accelerations ``u``.

        The same result as ``n`` calls of :meth:`step` with ``u`` (one decision of an
        environment). Eager (the default), it is exactly that loop. With ``compiled=True`` the
        ``n`` steps run as one ``torch.compile``'d function (``fullgraph=True, dynamic=False``,
        the steps unrolled, the all-pairs kernel on the whole batch), which removes the Python and
        dispatcher overhead that dominates small batches; it agrees with the eager loop to float
        rounding (about 1e-6 relative in float32 over a decision). One compilation per (scenario
        constants, mode, n, batch shape, dtype, device, readout), shared by every simulator of
        the process (:func:`decision_compile_seconds` sums their first-call times). The compiled
        path needs the all-pairs interaction (the neighbour path runs eagerly) and falls back to
        eager with one warning when ``torch.compile`` fails or the environment variable
        ``SWARM_NO_COMPILE`` is set.

        Args:
            u: (B, M, 3) defender accelerations, clipped componentwise to +-u_max; None is zero.
            n: physics steps (a positive int).
            compiled: run the compiled function; None uses ``self.compile_step_many`` (False
                unless set).

        Raises:
            RuntimeError: before reset, or when an engagement would run past t_final (checked
                before any step: the state is left untouched).
            ValueError: bad ``n``, or wrong shape, NaN or infinite ``u``; the state is left untouched.
        """
        return self._run_decision(u, n, compiled, None)[0]

    def decide(self, u, n: int, readout: Callable[[SimState, SimState], tuple[torch.Tensor, ...]], *,
               compiled: bool | None = None) -> tuple[SimState, tuple[torch.Tensor, ...]]:
        """:meth:`step_many`, then ``readout(before, after)`` on the states around the decision.

        The environments read their observation, reward and termination off the new state with a
        ``readout``; with ``compiled=True`` it is traced into the same compiled function as the
        ``n`` physics steps (one call, one fused graph: at B = 1 the per-operation overhead of
        building observations eagerly is as large as the compiled physics). ``readout`` must be a pure
        function of the two states returning a tuple of tensors, and hashable by value (a frozen
        dataclass): it is part of the compilation key. Eager, it is called after the steps.

        Compiled on CPU without a gradient, the decision runs from an ahead-of-time package
        (``torch.export`` and AOTInductor, :func:`swarm_env.sim.compilation.build_aot_package`): built once
        per configuration (about as long as a cold ``torch.compile``) into the compile cache
        (:func:`swarm_env.sim.compilation.compile_cache_dir`, folder ``aot``), loaded in milliseconds by every
        later process (no re-tracing); its key is the value of everything above, the ``repr`` of the
        readout and the source of its module and of this package (see
        :func:`swarm_env.sim.compilation.aot_package_path`). Elsewhere, and where a package cannot be built,
        ``torch.compile`` as in :meth:`step_many`.

        Returns:
            (the new state, the tuple ``readout(before, after)``).
        """
        return self._run_decision(u, n, compiled, readout)

    def _run_decision(self, u, n: int, compiled: bool | None, readout) -> tuple[SimState, tuple[torch.Tensor, ...]]:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int (physics steps), got {n!r}")
        st = self.state
        # one check (a device sync) on the fast path: steps left, and a finite state (else "over")
        if int(torch.where(_finite(st), st.step.max(), _NOT_FINITE)) > self.n_steps - n:
            _check_finite(self, st)
            if bool((st.step >= self.n_steps).any()):
                done = (st.step >= self.n_steps).nonzero().flatten().tolist()
                raise RuntimeError(
                    f"engagement(s) {done[:10]} already reached t_final = {self.scenario.t_final}; "
                    "reset them (reset() or reset(env_ids=...)) before stepping again"
                )
            over = st.step > self.n_steps - n
            ids = over.nonzero().flatten().tolist()
            left = int((self.n_steps - st.step[over]).min())
            raise RuntimeError(
                f"step_many(n={n}) would run engagement(s) {ids[:10]} past t_final = {self.scenario.t_final} "
                f"(only {left} step(s) remain); take fewer steps or reset them first"
            )
        if u is not None:
            u = self._check_input("u", u, (self.batch_size, self.n_defenders, 3))
        use = self.compile_step_many if compiled is None else bool(compiled)
        if use and self.interaction == "all_pairs":
            out = self._compiled_decision(st, self._eval, u, n, readout)
            if out is not None:
                self._state, self._eval, extra = out
                return self._state, extra
        ev, before = self._eval, st
        if self._native_step():  # the n steps in one native call (kernels/native_step.py)
            st, ev, _ = self._native_advance(st, ev, n=n, u=u)
        else:
            for _ in range(n):
                st, ev = self._advance(st, ev, u, None, None)
        self._state, self._eval = st, ev
        return st, (() if readout is None else tuple(readout(before, st)))

    def _decision_spec(self, n: int, readout=None, grad: bool = False) -> compilation.DecisionSpec:
        return compilation.DecisionSpec(self.params, self.mode, n, self.batch_size, self.n_attackers, self.n_defenders,
                                        self.dtype, self.device, grad, readout)

    def _compiled_decision(self, st: SimState, ev: Evaluation, u: torch.Tensor | None, n: int,
                           readout=None) -> tuple[SimState, Evaluation, tuple[torch.Tensor, ...]] | None:
        """n steps (and the readout) by the compiled function; None means: run them eagerly."""
        if u is None:
            u = torch.zeros_like(st.defender_pos)
        tensors = (*(getattr(st, f) for f in physics.STATE_FIELDS), *(getattr(ev, f) for f in physics.EVAL_FIELDS))
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in (u, *tensors))
        out = compilation.compiled_decision(self._decision_spec(n, readout, grad), (u, self._keys, self._episode, *tensors),
                                            functools.partial(physics.decision_function, self.params, self.mode, n, readout))
        if out is None:
            return None
        k, e = len(physics.STATE_FIELDS), len(physics.STATE_FIELDS) + len(physics.EVAL_FIELDS)
        return SimState(*out[:k]), Evaluation(*out[k:e]), tuple(out[e:])

    # -- rollout ------------------------------------------------------------------------------
    def rollout(
        self,
        controller: Controller | None = None,
        *,
        defender_pos: torch.Tensor | None = None,
        defender_vel: torch.Tensor | None = None,
        n_steps: int | None = None,
        record_positions: bool = False,
        reset: bool = False,
        seed: int | Sequence[int] | None = None,
        log_hazard: bool = False,
    ) -> Rollout:
        """Run on from the current state and record the history.

        Args:
            controller: callable ``state -> u`` (B, M, 3), called every physics step (an
                ``open_loop`` controller returns positions instead, see :data:`Controller`); None
                with no ``defender_pos`` means stationary defenders (u = 0).
            defender_pos: prescribed positions on the step grid, (T+1, M, 3) or (T+1, B, M, 3)
                where row j is the position at the rollout's j-th time (row 0 is not used: the
                current positions stand). Gradients flow to it in P1, P2 and P3.
            defender_vel: matching velocities (optional, observational only).
            n_steps: steps to take; default to t_final (or ``len(defender_pos) - 1``).
            record_positions: also record attacker and defender positions.
            reset: call ``reset(seed)`` first.
            log_hazard: also accumulate the HVU's and the attackers' hazards in log space
                (``Rollout.hvu_log_hazard``, ``attacker_log_hazard``), exact and differentiable for
                every distance, at the price of one more pass over the attacker-defender pairs per
                step (P1, P2, P3 only: the objective of the gradient-based optimisers).
        """
        if log_hazard and self.mode == "P0":
            raise ValueError("log_hazard=True needs a deterministic mode (P1, P2, P3): P0's hazards are 0 or infinite")
        if reset or self._state is None:
            self.reset(seed)
            if controller is not None and hasattr(controller, "reset"):
                controller.reset(self)
        open_loop = bool(getattr(controller, "open_loop", False))
        st = self.state
        remaining = int((self.n_steps - st.step).min())
        if defender_pos is not None:
            if controller is not None:
                raise ValueError("give either a controller or defender_pos, not both")
            traj = torch.as_tensor(defender_pos, dtype=self.dtype, device=self.device)
            if traj.dim() == 3:
                traj = traj[:, None].expand(-1, self.batch_size, -1, -1)
            if traj.dim() != 4 or traj.shape[1:] != (self.batch_size, self.n_defenders, 3):
                raise ValueError(
                    f"defender_pos: expected (T+1, M, 3) or (T+1, B, M, 3) with B={self.batch_size}, "
                    f"M={self.n_defenders}; got {tuple(traj.shape)}"
                )
            n_steps = traj.shape[0] - 1 if n_steps is None else n_steps
            if n_steps > traj.shape[0] - 1:
                raise ValueError(f"defender_pos has {traj.shape[0] - 1} steps, fewer than n_steps={n_steps}")
            vel = None
            if defender_vel is not None:
                vel = torch.as_tensor(defender_vel, dtype=self.dtype, device=self.device)
                if vel.dim() == 3:
                    vel = vel[:, None].expand(-1, self.batch_size, -1, -1)
        n_steps = remaining if n_steps is None else int(n_steps)
        if n_steps > remaining:
            raise ValueError(f"n_steps={n_steps} would run past t_final ({remaining} steps remain)")
        if self._native_step(log_hazard):  # the same loop on the native step
            return self._native_rollout(controller, traj if defender_pos is not None else None,
                                        vel if defender_pos is not None else None, n_steps, record_positions, log_hazard)
        rec = {k: [getattr(st, k)] for k in ("hvu_q", "attacker_q", "defender_q", "hvu_log_q")}
        pos_a, pos_d = ([st.attacker_pos], [st.defender_pos]) if record_positions else (None, None)
        ev = self._eval
        t0 = st.t[0]
        haz_hvu: list[torch.Tensor] = []
        haz_att: list[torch.Tensor] = []
        for j in range(1, n_steps + 1):
            if log_hazard:  # rates on the state at t_k, like the factors of this step
                _, _, e_att, e_def = self._weights(st)
                lh, la = kernels.log_hazards(self.params, st.attacker_pos, st.defender_pos, st.hvu_pos, e_att, e_def)
                if self.mode == "P3":  # dropped attackers are not fired at: their hazard freezes
                    la = torch.where(st.attacker_alive, la, LOG_ZERO)
                haz_hvu.append(lh)
                haz_att.append(la)
            if defender_pos is not None:
                st, ev = self._advance(st, ev, None, traj[j], None if vel is None else vel[j])
            elif open_loop:
                pos = self._check_input("controller positions", controller(st), st.defender_pos.shape)
                st, ev = self._advance(st, ev, None, pos, None)
            else:
                u = None if controller is None else self._check_input("controller output", controller(st), st.defender_pos.shape)
                st, ev = self._advance(st, ev, u, None, None)
            for k, lst in rec.items():
                lst.append(getattr(st, k))
            if record_positions:
                pos_a.append(st.attacker_pos)
                pos_d.append(st.defender_pos)
        self._state, self._eval = st, ev
        _check_finite(self, st)  # once per rollout, not per step
        t = t0 + self.dt * torch.arange(n_steps + 1, dtype=self.dtype, device=self.device)
        log_h0 = log_ha = None
        if log_hazard:  # the accumulated hazards of this rollout (from its start), in log space
            zero = torch.full_like(rec["hvu_log_q"][0], LOG_ZERO)
            log_h0 = torch.logcumsumexp(torch.stack([zero, *haz_hvu]), 0)
            log_ha = (torch.logsumexp(torch.stack(haz_att), 0) if haz_att
                      else torch.full_like(st.attacker_q, LOG_ZERO))
        return Rollout(
            t=t,
            hvu_q=torch.stack(rec["hvu_q"]),
            attacker_q=torch.stack(rec["attacker_q"]),
            defender_q=torch.stack(rec["defender_q"]),
            hvu_log_q=torch.stack(rec["hvu_log_q"]),
            attacker_pos=torch.stack(pos_a) if record_positions else None,
            defender_pos=torch.stack(pos_d) if record_positions else None,
            final=st,
            hvu_log_hazard=log_h0,
            attacker_log_hazard=log_ha,
        )

    def _native_rollout(self, controller, traj: torch.Tensor | None, vel: torch.Tensor | None, n_steps: int,
                        record_positions: bool, log_hazard: bool) -> Rollout:
        """:meth:`rollout`'s loop on the native step (its arguments already checked there).

        A prescribed trajectory is one call for all n_steps (P0 without gradient: segments that bound
        the memory of the draws), its gradient one reverse sweep; a controller is called every step,
        each step one native call (chained by autograd)."""
        st = st0 = self.state
        ev = self._eval
        parts: list[native_step.Extras] = []
        opts = dict(log_hazard=log_hazard, record=record_positions)
        if traj is not None:
            seg = n_steps
            if self.mode == "P0" and not torch.is_grad_enabled():
                seg = max(1, native_step.DRAWS_BUDGET // max(1, self.batch_size * (1 + self.n_attackers + self.n_defenders)))
            for j in range(0, n_steps, seg):
                k = min(seg, n_steps - j)
                st, ev, ex = self._native_advance(st, ev, n=k, s_seq=traj[j + 1 : j + 1 + k].contiguous(),
                                                  w_seq=None if vel is None else vel[j + 1 : j + 1 + k].contiguous(),
                                                  **opts)
                parts.append(ex)
        else:
            open_loop = bool(getattr(controller, "open_loop", False))
            shape = st.defender_pos.shape
            for _ in range(n_steps):
                if controller is None:
                    st, ev, ex = self._native_advance(st, ev, **opts)
                elif open_loop:
                    pos = self._check_input("controller positions", controller(st), shape)
                    st, ev, ex = self._native_advance(st, ev, s_seq=pos[None], **opts)
                else:
                    u = self._check_input("controller output", controller(st), shape)
                    st, ev, ex = self._native_advance(st, ev, u=u, **opts)
                parts.append(ex)
        self._state, self._eval = st, ev
        _check_finite(self, st)  # once per rollout, not per step

        def hist(name: str, first: torch.Tensor) -> torch.Tensor:
            return torch.cat([first[None], *(getattr(p, name) for p in parts)])

        t = st0.t[0] + self.dt * torch.arange(n_steps + 1, dtype=self.dtype, device=self.device)
        log_h0 = log_ha = None
        if log_hazard:  # the accumulated hazards of this rollout (from its start), in log space
            zero = torch.full_like(st0.hvu_log_q, LOG_ZERO)
            log_h0 = torch.logcumsumexp(hist("hvu_log_hazard", zero), 0)
            log_ha = (torch.logsumexp(torch.cat([p.attacker_log_hazard for p in parts]), 0) if parts
                      else torch.full_like(st.attacker_q, LOG_ZERO))
        return Rollout(
            t=t,
            hvu_q=hist("hvu_q", st0.hvu_q),
            attacker_q=hist("attacker_q", st0.attacker_q),
            defender_q=hist("defender_q", st0.defender_q),
            hvu_log_q=hist("hvu_log_q", st0.hvu_log_q),
            attacker_pos=hist("attacker_pos", st0.attacker_pos) if record_positions else None,
            defender_pos=hist("defender_pos", st0.defender_pos) if record_positions else None,
            final=st,
            hvu_log_hazard=log_h0,
            attacker_log_hazard=log_ha,
        )


class NonFiniteStateError(ValueError):
    """The simulated state became NaN or infinite (the scenario's values overflow the arithmetic)."""


_NOT_FINITE = 2**62  # stands in for the step count of a non-finite state in the fused check


def max_coordinate(dtype: torch.dtype) -> float:
    """The largest |coordinate| a simulation in ``dtype`` takes: squared distances of points this far
    apart (|x - y|^2 <= 12 max^2) stay finite in ``dtype`` (5.3e18 in float32, 3.8e153 in float64)."""
    return math.sqrt(torch.finfo(dtype).max / 12.0) * 0.99


def _check_values(name: str, v: torch.Tensor) -> None:
    """Positions or velocities given by a user: finite, and within :func:`max_coordinate`."""
    v = v.detach()
    if not torch.isfinite(v).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    if v.numel() and float(v.abs().max()) > max_coordinate(v.dtype):
        raise ValueError(f"{name}: |value| up to {float(v.abs().max()):.3g} is beyond what {str(v.dtype).removeprefix('torch.')} "
                         f"resolves here (squared distances would overflow past {max_coordinate(v.dtype):.3g}); use "
                         "float64 or coordinates closer to the HVU")


def _finite(st: SimState) -> torch.Tensor:
    """A 0-d bool tensor: are the positions, velocities and attacker Q of ``st`` all finite, and the
    positions within :func:`max_coordinate`? (A sum is NaN or infinite when any term is; no host sync.)"""
    total = st.attacker_pos.sum() + st.attacker_vel.sum() + st.defender_pos.sum() + st.defender_vel.sum()
    big = torch.maximum(st.attacker_pos.abs().amax(), st.defender_pos.abs().amax()) if st.defender_pos.numel() \
        else st.attacker_pos.abs().amax()
    return torch.isfinite(total + st.attacker_q.sum()) & (big <= max_coordinate(st.attacker_pos.dtype))


def _check_finite(sim: Simulator, st: SimState) -> None:
    """Raise :class:`NonFiniteStateError` naming the engagements and the time if ``st`` is not finite."""
    if bool(_finite(st)):
        return
    parts = (st.attacker_pos, st.attacker_vel, st.defender_pos, st.defender_vel)
    bad = torch.zeros(st.t.shape, dtype=torch.bool, device=st.t.device)
    limit = max_coordinate(st.attacker_pos.dtype)
    for x in parts:
        bad |= ~torch.isfinite(x).flatten(1).all(1)
    for x in parts[::2]:
        bad |= (x.abs() > limit).flatten(1).any(1)
    bad |= ~torch.isfinite(st.attacker_q).all(1)
    ids = bad.nonzero().flatten().tolist()
    t = float(st.t[ids[0]]) if ids else float("nan")
    raise NonFiniteStateError(
        f"the state of engagement(s) {ids[:10]} became NaN or infinite, or its positions passed "
        f"{limit:.3g}, by t = {t:g} (scenario {sim.scenario.name!r}, dt = {sim.dt:g}, "
        f"{str(sim.dtype).removeprefix('torch.')}): its values are beyond what the integration resolves; lower dt or "
        "the gains / accelerations, or use float64. Reset before stepping again"
    )


def initial_layout(
    scenario: Scenario, seed: int, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """The seeded initial layout of one engagement: attacker (N, 3) and defender (M, 3) positions.

    Pass them to ``reset(attacker_pos=..., defender_pos=...)`` of a batch to run many P0
    realisations from one layout (paired comparisons of controllers).
    """
    sim = Simulator(scenario, batch_size=1, seed=seed, device=device, dtype=dtype)
    st = sim.reset()
    return st.attacker_pos[0].clone(), st.defender_pos[0].clone()


def layout_set(
    scenario: Scenario, layout_seed: int, attacker_seeds: Sequence[int], runs: int = 1,
    device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Initial positions of a layout set: (L * runs, N, 3) attackers and (M, 3) defenders.

    Our deployment is fixed, the swarm is not: the defenders are ``layout_seed``'s in every
    engagement, the attackers of layout l are ``initial_layout(scenario, attacker_seeds[l])``'s,
    repeated ``runs`` times (engagement ``l * runs + r`` is layout l's r-th). The one construction
    of held-out evaluation sets, robust plans over layouts and training batches over layouts.
    """
    seeds = [int(x) for x in attacker_seeds]
    if not seeds:
        raise ValueError("attacker_seeds: give at least one layout seed")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs must be a positive int, got {runs!r}")
    dfd = initial_layout(scenario, layout_seed, device=device, dtype=dtype)[1]
    first: dict[int, torch.Tensor] = {}
    for x in seeds:
        if x not in first:
            first[x] = initial_layout(scenario, x, device=device, dtype=dtype)[0]
    return torch.stack([first[x] for x in seeds]).repeat_interleave(runs, dim=0), dfd


def _scatter(old, ids: torch.Tensor, new):
    """Copy of dataclass ``old`` with rows ``ids`` replaced by ``new`` (no in-place change of old)."""
    out = {}
    for f in fields(old):
        a = getattr(old, f.name)
        out[f.name] = a.index_copy(0, ids, getattr(new, f.name).to(a.dtype))
    return type(old)(**out)
