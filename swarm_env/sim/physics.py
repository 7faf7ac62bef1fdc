"""One physics step of MODEL.md on batched state: the mode rules and the velocity-Verlet integrator.

Pure functions of tensors (Brax's ``step``, gymnax's ``step_env``): :func:`advance` maps the state
at t_k and its cached pair evaluation to the state at t_{k+1} and its evaluation, for B
engagements at once; nothing is modified in place, so the step is differentiable with torch
autograd. The :class:`~swarm_env.sim.simulator.Simulator` holds the state and calls it; the
compiled decisions of the environments trace the same function (:func:`decision_function`); the
pair evaluation itself is behind :func:`swarm_env.sim.kernels.evaluate`. Nothing else in the
project integrates physics.

Mode rules (MODEL.md, "The four modes"):

=====  =====================  ===================  ==========================================
mode   force weight c         shooter weight e     removal
=====  =====================  ===================  ==========================================
P1     1                      Q                    never
P2     Q                      Q                    never
P3     1[Q >= 0.5]            1[Q >= 0.5]          below 0.5: stops, Q freezes, not fired at
P0     alive flag             alive flag           random: destroyed with prob 1 - r_j
=====  =====================  ===================  ==========================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, replace

import torch

from . import kernels, rng
from .kernels import Evaluation
from .model import Params, saturate
from .state import SimState

__all__ = ["EVAL_FIELDS", "STATE_FIELDS", "advance", "decision_function", "evaluate_state", "weights"]

STATE_FIELDS = tuple(f.name for f in fields(SimState))
EVAL_FIELDS = ("force", "log_att", "log_def", "log_hvu")


def weights(mode: str, st: SimState, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Force weights c and shooter weights e of attackers and defenders (MODEL.md table)."""
    if mode == "P1":
        return torch.ones_like(st.attacker_q), torch.ones_like(st.defender_q), st.attacker_q, st.defender_q
    if mode == "P2":
        return st.attacker_q, st.defender_q, st.attacker_q, st.defender_q
    ca = st.attacker_alive.to(dtype)
    cd = st.defender_alive.to(dtype)
    return ca, cd, ca, cd


def evaluate_state(p: Params, mode: str, st: SimState, **kernel_options) -> Evaluation:
    """The pair evaluation of the configuration ``st`` under ``mode``'s weights
    (``kernel_options``: those of :func:`swarm_env.sim.kernels.evaluate`)."""
    ca, cd, ea, ed = weights(mode, st, st.attacker_pos.dtype)
    return kernels.evaluate(p, st.attacker_pos, st.defender_pos, st.hvu_pos, ca, cd, ea, ed, **kernel_options)


def advance(p: Params, mode: str, st: SimState, ev: Evaluation, u, s_next, w_next, *, keys: torch.Tensor,
            episode: torch.Tensor, evaluate: Callable[[SimState], Evaluation]) -> tuple[SimState, Evaluation]:
    """One physics step from t_k to t_{k+1} (MODEL.md, "Integration").

    Args:
        p: physics constants; mode: "P0" ... "P3".
        st, ev: the state at t_k and the pair evaluation of its configuration (F_k, the factors).
        u: (B, M, 3) defender accelerations (clipped to +-u_max here) or None (zero), when
            ``s_next`` is None; s_next: the prescribed defender positions at t_{k+1} (open loop),
            w_next their velocities (None: the finite difference over the step).
        keys, episode: (B,) int64 engagement keys and episode counters of the P0 draws
            (:mod:`swarm_env.sim.rng`).
        evaluate: the pair evaluation of a configuration (the simulator's chosen path).

    Returns:
        (the state at t_{k+1}, its evaluation): F_{k+1} is the next step's F_k.
    """
    dt = p.dt
    masked = mode in ("P0", "P3")
    dtype = st.attacker_pos.dtype

    # 1-2. attackers: half kick and drift with F_k (the cached evaluation at t_k)
    v_half = st.attacker_vel + (0.5 * dt) * saturate(ev.force - p.damping * st.attacker_vel, p.a_max)
    x_next = st.attacker_pos + dt * v_half
    if masked:
        x_next = torch.where(st.attacker_alive[..., None], x_next, st.attacker_pos)

    # 3. defenders: double integrator under u, or the prescribed trajectory
    if s_next is None:
        if u is None:
            u = torch.zeros_like(st.defender_pos)
        u = u.clamp(-p.u_max, p.u_max)
        w_new = st.defender_vel + dt * u
        if p.v_max is not None:
            w_new = saturate(w_new, p.v_max)
            s_next = st.defender_pos + (0.5 * dt) * (st.defender_vel + w_new)
        else:
            s_next = st.defender_pos + dt * st.defender_vel + (0.5 * dt * dt) * u
        w_next = w_new
    elif w_next is None:
        w_next = (s_next - st.defender_pos) / dt
    if masked:
        s_next = torch.where(st.defender_alive[..., None], s_next, st.defender_pos)

    # 4. attrition (factors from the configuration at t_k) and removals
    if mode == "P0":
        n, m = st.attacker_pos.shape[1], st.defender_pos.shape[1]
        draws = rng.uniform(keys, episode, rng.STREAM_P0, st.step, 1 + n + m, dtype)
        hvu_alive = st.hvu_alive & (draws[:, 0] < torch.exp(ev.log_hvu))
        att_alive = st.attacker_alive & (draws[:, 1 : 1 + n] < torch.exp(ev.log_att))
        def_alive = st.defender_alive & (draws[:, 1 + n :] < torch.exp(ev.log_def))
        att_q, def_q, hvu_q = att_alive.to(dtype), def_alive.to(dtype), hvu_alive.to(dtype)
        # the HVU's conditional log-survival given the realised path of everything else: it is static
        # and shoots nobody, so its factors do not depend on its own flag (Rao-Blackwell; stats.py)
        hvu_log_q = st.hvu_log_q + ev.log_hvu
    else:
        log_att, log_def = ev.log_att, ev.log_def
        if mode == "P3":  # dropped agents are not fired at: their Q freezes
            log_att = torch.where(st.attacker_alive, log_att, 0.0)
            log_def = torch.where(st.defender_alive, log_def, 0.0)
        att_q = st.attacker_q * torch.exp(log_att)
        def_q = st.defender_q * torch.exp(log_def)
        hvu_log_q = st.hvu_log_q + ev.log_hvu
        hvu_q = st.hvu_q * torch.exp(ev.log_hvu)
        if mode == "P3":
            thr = p.threshold
            att_alive = st.attacker_alive & (att_q >= thr)
            def_alive = st.defender_alive & (def_q >= thr)
            hvu_alive = hvu_q >= thr
        else:
            att_alive, def_alive, hvu_alive = st.attacker_alive, st.defender_alive, st.hvu_alive

    if masked:
        w_next = torch.where(def_alive[..., None], w_next, 0.0)
    nxt = SimState(
        t=(st.step + 1).to(st.t.dtype) * dt,  # from the step count: no float drift
        step=st.step + 1,
        attacker_pos=x_next,
        attacker_vel=v_half,  # completed below
        attacker_q=att_q,
        attacker_alive=att_alive,
        defender_pos=s_next,
        defender_vel=w_next,
        defender_q=def_q,
        defender_alive=def_alive,
        hvu_pos=st.hvu_pos,
        hvu_q=hvu_q,
        hvu_alive=hvu_alive,
        hvu_log_q=hvu_log_q,
    )
    # 5. F_{k+1} on the new configuration; second half kick
    ev_next = evaluate(nxt)
    v_next = v_half + (0.5 * dt) * saturate(ev_next.force - p.damping * v_half, p.a_max)
    if masked:
        v_next = torch.where(att_alive[..., None], v_next, 0.0)
    return replace(nxt, attacker_vel=v_next), ev_next


def decision_function(p: Params, mode: str, n: int, readout=None):
    """The pure function ``(u, keys, episode, *state tensors, *evaluation tensors) -> new tensors`` of
    ``n`` physics steps with the held accelerations ``u`` (one decision of an environment), for
    :func:`swarm_env.sim.compilation.compiled_decision` to compile.

    The state and evaluation tensors are in the order of :data:`STATE_FIELDS` and
    :data:`EVAL_FIELDS`; the outputs are the new state's and evaluation's tensors, then
    ``readout(before, after)``'s. The pair kernel runs on the whole batch (no Python chunk loop:
    inductor fuses the passes, so chunking for cache buys nothing).
    """
    n_state = len(STATE_FIELDS)

    def whole_batch(st: SimState) -> Evaluation:
        ca, cd, ea, ed = weights(mode, st, st.attacker_pos.dtype)
        return kernels.evaluate_block(p, st.attacker_pos, st.defender_pos, st.hvu_pos, ca, cd, ea, ed)

    def decision(u, keys, episode, *tensors):
        st = SimState(*tensors[:n_state])
        ev = Evaluation(*tensors[n_state:])
        before = st
        for _ in range(n):  # unrolled by the tracer
            st, ev = advance(p, mode, st, ev, u, None, None, keys=keys, episode=episode, evaluate=whole_batch)
        extra = () if readout is None else tuple(readout(before, st))
        return tuple(getattr(st, f) for f in STATE_FIELDS) + tuple(getattr(ev, f) for f in EVAL_FIELDS) + extra

    return decision
