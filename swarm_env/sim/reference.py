"""A plain, per-engagement NumPy implementation of one step of MODEL.md.

This is the slow, obvious reference (gymnax style): it writes every formula of MODEL.md as
stated, with explicit difference vectors and no batching tricks. The tests check the fast
:class:`~swarm_env.sim.simulator.Simulator` against it in every mode, and the benchmark times it
(looping over engagements) to report the simulator's speed as a ratio.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erfc

from .scenario import Scenario

__all__ = ["RefState", "reference_step"]


@dataclass
class RefState:
    """One engagement (no batch dimension), float64 NumPy arrays."""

    x: np.ndarray  # (N, 3) attacker positions
    v: np.ndarray  # (N, 3)
    qa: np.ndarray  # (N,)
    alive_a: np.ndarray  # (N,) bool
    s: np.ndarray  # (M, 3)
    w: np.ndarray  # (M, 3)
    qd: np.ndarray  # (M,)
    alive_d: np.ndarray  # (M,) bool
    h: np.ndarray  # (3,)
    q0: float
    alive_0: bool
    f: np.ndarray | None = None  # cached F of this configuration (one force evaluation per step)


def _phi(z: np.ndarray) -> np.ndarray:
    return erfc(z / np.sqrt(2.0))


def _weights(sc: Scenario, st: RefState):
    if sc.mode == "P1":
        return np.ones_like(st.qa), np.ones_like(st.qd), st.qa, st.qd
    if sc.mode == "P2":
        return st.qa, st.qd, st.qa, st.qd
    ca, cd = st.alive_a.astype(float), st.alive_d.astype(float)
    return ca, cd, ca, cd


def attacker_force(sc: Scenario, x: np.ndarray, s: np.ndarray, h: np.ndarray, c_a: np.ndarray, c_d: np.ndarray) -> np.ndarray:
    """Position-dependent part F of the attacker acceleration (MODEL.md, Attacker dynamics)."""
    xij = x[:, None, :] - x[None, :, :]  # (N, N, 3): x_i - x_j
    r = np.linalg.norm(xij, axis=-1)
    rc = np.maximum(r, sc.r_min)
    g = np.where(r < sc.d1, sc.alpha_cohesion * (sc.d0 / rc**2 - 1.0 / rc), 0.0)
    np.fill_diagonal(g, 0.0)  # j != i
    f = ((c_a[None, :] * g / rc)[..., None] * xij).sum(1)
    sik = x[:, None, :] - s[None, :, :]  # (N, M, 3): x_i - s_k
    r = np.linalg.norm(sik, axis=-1)
    rc = np.maximum(r, sc.r_min)
    g = np.where(r < sc.s0, sc.alpha_repulsion * (sc.s0 / rc**2 - 1.0 / rc), 0.0)
    f += ((c_d[None, :] * g / rc)[..., None] * sik).sum(1)
    hi = h[None, :] - x
    f += sc.k_leader * hi / np.maximum(np.linalg.norm(hi, axis=-1, keepdims=True), sc.r_min)
    return f


def _sat(a: np.ndarray, amax: float) -> np.ndarray:
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return np.where(n > amax, a * amax / np.maximum(n, 1e-300), a)


def reference_step(sc: Scenario, st: RefState, u: np.ndarray, omega: np.ndarray | None = None) -> RefState:
    """One physics step dt of one engagement.

    Args:
        sc: the scenario (its ``mode`` decides the rules).
        st: the state at t_k.
        u: (M, 3) defender accelerations (clipped to the box bound here).
        omega: for P0, the uniform draws (1 + N + M,) for the HVU, the attackers and the
            defenders in that order.
    """
    dt, mode = sc.dt, sc.mode
    masked = mode in ("P0", "P3")
    ca, cd, ea, ed = _weights(sc, st)

    # 1. rates and forces on the configuration at t_k
    d_ad = np.linalg.norm(st.x[:, None, :] - st.s[None, :, :], axis=-1) ** 2  # (N, M) |s_ik|^2
    d_att = sc.lambda_d * _phi(d_ad / sc.sigma_d)  # defender k destroys attacker i
    d_def = sc.lambda_a * _phi(d_ad / sc.sigma_a)  # attacker i destroys defender k
    d_hvu = sc.lambda_a * _phi(np.linalg.norm(st.h - st.x, axis=-1) ** 2 / sc.sigma_a)
    f_k = st.f if st.f is not None else attacker_force(sc, st.x, st.s, st.h, ca, cd)

    # 2. attackers: half kick, drift
    v_half = st.v + 0.5 * dt * _sat(f_k - sc.damping * st.v, sc.attacker_max_accel)
    x_new = st.x + dt * v_half
    if masked:
        x_new = np.where(st.alive_a[:, None], x_new, st.x)

    # 3. defenders: double integrator
    u = np.clip(u, -sc.defender_max_accel, sc.defender_max_accel)
    w_new = st.w + dt * u
    if sc.defender_max_speed is not None:
        w_new = _sat(w_new, sc.defender_max_speed)
        s_new = st.s + 0.5 * dt * (st.w + w_new)
    else:
        s_new = st.s + dt * st.w + 0.5 * dt * dt * u
    if masked:
        s_new = np.where(st.alive_d[:, None], s_new, st.s)

    # 4. attrition
    fa = np.prod(1.0 - d_att * ed[None, :] * dt, axis=1)  # (N,)
    fd = np.prod(1.0 - d_def * ea[:, None] * dt, axis=0)  # (M,)
    f0 = float(np.prod(1.0 - d_hvu * ea * dt))
    n = st.x.shape[0]
    if mode == "P0":
        assert omega is not None, "P0 needs the uniform draws omega"
        alive_0 = bool(st.alive_0 and not omega[0] >= f0)
        alive_a = st.alive_a & ~(omega[1 : 1 + n] >= fa)
        alive_d = st.alive_d & ~(omega[1 + n :] >= fd)
        qa, qd, q0 = alive_a.astype(float), alive_d.astype(float), float(alive_0)
    else:
        if mode == "P3":  # dropped agents are not fired at
            fa = np.where(st.alive_a, fa, 1.0)
            fd = np.where(st.alive_d, fd, 1.0)
        qa, qd, q0 = st.qa * fa, st.qd * fd, st.q0 * f0
        if mode == "P3":
            thr = sc.survival_threshold
            alive_a, alive_d, alive_0 = st.alive_a & (qa >= thr), st.alive_d & (qd >= thr), q0 >= thr
        else:
            alive_a, alive_d, alive_0 = st.alive_a, st.alive_d, st.alive_0

    # 5. forces on the new configuration, second half kick
    new = RefState(x_new, v_half, qa, alive_a, s_new, w_new, qd, alive_d, st.h, q0, alive_0)
    ca, cd, _, _ = _weights(sc, new)
    f_new = attacker_force(sc, x_new, s_new, st.h, ca, cd)
    v_new = v_half + 0.5 * dt * _sat(f_new - sc.damping * v_half, sc.attacker_max_accel)
    if masked:
        v_new = np.where(alive_a[:, None], v_new, 0.0)
        new.w = np.where(alive_d[:, None], w_new, 0.0)
    new.v = v_new
    new.f = f_new
    return new
