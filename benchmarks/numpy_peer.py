"""A vectorised NumPy step of MODEL.md: the peer every "x NumPy" figure is measured against.

One engagement, no batch dimension and no Python loop over agents: the pair terms are
(N, N) and (N, M) arrays, the pair sums matrix products. It is what a competent NumPy
implementation of the model looks like (the slow, obvious one that writes out every difference
vector is :mod:`swarm_env.sim.reference`, which the tests use as the oracle; this one is checked
against it by :func:`check_against_reference` and ``tests/test_numpy_peer.py``):

* squared distances in the Gram form ``|x_i|^2 + |y_j|^2 - 2 x_i . y_j`` on coordinates centred on
  the swarm (one matrix product, no (N, N, 3) difference array),
* the force sums as ``x_i sum_j w_ij - sum_j w_ij y_j`` (one matrix product against ``[c y, c]``),
* one force evaluation per step (velocity Verlet; the evaluation at t_{k+1} is kept),
* the damage kernel through ``scipy.special.erfc``, its argument capped where it underflows
  (the simulator does the same: denormals are slow on CPUs),
* float32 or float64 (the benchmark uses the simulator's dtype).

The same modes as the simulator (P0 with explicit uniform draws ``omega`` as in the reference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import erfc

from swarm_env.sim.scenario import Scenario

__all__ = ["NumpyPeer", "PeerState", "check_against_reference"]


@dataclass
class PeerState:
    """One engagement; the fields of :class:`swarm_env.sim.reference.RefState` plus the cached evaluation."""

    x: np.ndarray  # (N, 3)
    v: np.ndarray
    qa: np.ndarray  # (N,)
    alive_a: np.ndarray  # (N,) bool
    s: np.ndarray  # (M, 3)
    w: np.ndarray
    qd: np.ndarray  # (M,)
    alive_d: np.ndarray
    h: np.ndarray  # (3,)
    q0: float
    alive_0: bool
    ev: tuple | None = None  # (force, factor_att, factor_def, factor_hvu) of this configuration


class NumpyPeer:
    """Steps one engagement of scenario ``sc`` in NumPy (``dtype`` float32 or float64)."""

    def __init__(self, sc: Scenario, dtype=np.float32) -> None:
        self.sc, self.mode, self.dtype = sc, sc.mode, np.dtype(dtype)
        self.cap = 8.0 if self.dtype == np.float32 else 25.0  # erfc(cap) is negligible, not denormal
        self.ka = 1.0 / (sc.sigma_a * math.sqrt(2.0))
        self.kd = 1.0 / (sc.sigma_d * math.sqrt(2.0))

    def state(self, x, v, qa, alive_a, s, w, qd, alive_d, h, q0=1.0, alive_0=True) -> PeerState:
        f = lambda a: np.asarray(a, dtype=self.dtype)  # noqa: E731
        st = PeerState(f(x), f(v), f(qa), np.asarray(alive_a, bool), f(s), f(w), f(qd), np.asarray(alive_d, bool),
                       f(h), float(q0), bool(alive_0))
        st.ev = self.evaluate(st)
        return st

    def _weights(self, st: PeerState):
        if self.mode == "P1":
            return np.ones_like(st.qa), np.ones_like(st.qd), st.qa, st.qd
        if self.mode == "P2":
            return st.qa, st.qd, st.qa, st.qd
        ca, cd = st.alive_a.astype(self.dtype), st.alive_d.astype(self.dtype)
        return ca, cd, ca, cd

    def _pairs(self, xc, sq, y, cutoff_sq, r_zero, alpha, c):
        """Squared distances (N, K) to the points y and the force sum of the weights g(r)/r c_j."""
        sc = self.sc
        r2 = sq[:, None] + (y * y).sum(1)[None, :] - 2.0 * (xc @ y.T)
        inv = 1.0 / np.sqrt(np.maximum(r2, sc.r_min**2))
        inv[r2 >= cutoff_sq] = 0.0
        w = alpha * inv * inv * (r_zero * inv - 1.0)  # g(r) / r
        agg = w @ np.concatenate([y * c[:, None], c[:, None]], 1)
        return r2, xc * agg[:, 3:] - agg[:, :3]

    def evaluate(self, st: PeerState):
        """(F (N, 3), attacker factors (N,), defender factors (M,), HVU factor) of the configuration."""
        sc = self.sc
        ca, cd, ea, ed = self._weights(st)
        centre = st.x.mean(0)
        xc, sc_, hc = st.x - centre, st.s - centre, st.h - centre
        sq = (xc * xc).sum(1)
        r2, force = self._pairs(xc, sq, xc, sc.d1**2, sc.d0, sc.alpha_cohesion, ca)
        # j = i: r2 is 0 (up to rounding) on the diagonal; it is excluded, not clamped
        np.fill_diagonal(r2, np.inf)
        hx = hc[None, :] - xc
        rh2 = (hx * hx).sum(1)
        force += hx * (sc.k_leader / np.sqrt(np.maximum(rh2, sc.r_min**2)))[:, None]
        dt = sc.dt
        f_hvu = float(np.prod(1.0 - (sc.lambda_a * dt) * erfc(np.minimum(rh2 * self.ka, self.cap)) * ea))
        if st.s.shape[0] == 0:
            return force, np.ones_like(st.qa), np.ones_like(st.qd), f_hvu
        r2, f_rep = self._pairs(xc, sq, sc_, sc.s0**2, sc.s0, sc.alpha_repulsion, cd)
        force += f_rep
        r2 = np.maximum(r2, 0.0)
        f_att = np.prod(1.0 - (sc.lambda_d * dt) * erfc(np.minimum(r2 * self.kd, self.cap)) * ed[None, :], axis=1)
        f_def = np.prod(1.0 - (sc.lambda_a * dt) * erfc(np.minimum(r2 * self.ka, self.cap)) * ea[:, None], axis=0)
        return force, f_att, f_def, f_hvu

    def _sat(self, a: np.ndarray, a_max: float) -> np.ndarray:
        n2 = (a * a).sum(1, keepdims=True)
        return a * (a_max / np.sqrt(np.maximum(n2, a_max * a_max)))

    def step(self, st: PeerState, u: np.ndarray, omega: np.ndarray | None = None) -> PeerState:
        """One physics step dt (MODEL.md, Integration); ``omega`` (1 + N + M,) are P0's draws."""
        sc, mode, dt = self.sc, self.mode, self.sc.dt
        masked = mode in ("P0", "P3")
        force, fa, fd, f0 = st.ev
        v_half = st.v + (0.5 * dt) * self._sat(force - sc.damping * st.v, sc.attacker_max_accel)
        x_new = st.x + dt * v_half
        u = np.clip(u, -sc.defender_max_accel, sc.defender_max_accel).astype(self.dtype)
        w_new = st.w + dt * u
        if sc.defender_max_speed is not None:
            w_new = self._sat(w_new, sc.defender_max_speed)
            s_new = st.s + (0.5 * dt) * (st.w + w_new)
        else:
            s_new = st.s + dt * st.w + (0.5 * dt * dt) * u
        if masked:
            x_new = np.where(st.alive_a[:, None], x_new, st.x)
            s_new = np.where(st.alive_d[:, None], s_new, st.s)
        n = st.x.shape[0]
        if mode == "P0":
            if omega is None:
                raise ValueError("P0 needs the uniform draws omega")
            alive_0 = bool(st.alive_0 and omega[0] < f0)
            alive_a = st.alive_a & (omega[1 : 1 + n] < fa)
            alive_d = st.alive_d & (omega[1 + n :] < fd)
            qa, qd, q0 = alive_a.astype(self.dtype), alive_d.astype(self.dtype), float(alive_0)
        else:
            if mode == "P3":  # dropped agents are not fired at
                fa, fd = np.where(st.alive_a, fa, 1.0), np.where(st.alive_d, fd, 1.0)
            qa, qd, q0 = (st.qa * fa).astype(self.dtype), (st.qd * fd).astype(self.dtype), st.q0 * f0
            alive_a, alive_d, alive_0 = st.alive_a, st.alive_d, st.alive_0
            if mode == "P3":
                thr = sc.survival_threshold
                alive_a, alive_d, alive_0 = alive_a & (qa >= thr), alive_d & (qd >= thr), q0 >= thr
        new = PeerState(x_new, v_half, qa, alive_a, s_new, w_new, qd, alive_d, st.h, q0, alive_0)
        new.ev = self.evaluate(new)
        v_new = v_half + (0.5 * dt) * self._sat(new.ev[0] - sc.damping * v_half, sc.attacker_max_accel)
        if masked:
            v_new = np.where(alive_a[:, None], v_new, 0.0)
            new.w = np.where(alive_d[:, None], w_new, 0.0)
        return replace(new, v=v_new)


def check_against_reference(sc: Scenario, steps: int = 40, seed: int = 0, dtype=np.float64,
                            into: int = 0) -> float:
    """Largest relative difference of positions and Q between the peer and :mod:`swarm_env.sim.reference`.

    Both step the seeded layout of ``sc`` (its mode; P0 with the same draws) for ``steps`` steps
    under a fixed random control, after ``into`` steps of the simulator (float64) into the engagement.
    """
    import torch

    from swarm_env import Simulator
    from swarm_env.sim.reference import RefState, reference_step

    sim = Simulator(sc, 1, seed=seed, dtype=torch.float64)
    sim.reset()
    if into:
        sim.rollout(n_steps=into)
    s = sim.state
    g = lambda t: t[0].numpy()  # noqa: E731
    args = (g(s.attacker_pos), g(s.attacker_vel), g(s.attacker_q), g(s.attacker_alive), g(s.defender_pos),
            g(s.defender_vel), g(s.defender_q), g(s.defender_alive), g(s.hvu_pos), float(s.hvu_q[0]),
            bool(s.hvu_alive[0]))
    peer = NumpyPeer(sc, dtype)
    a = peer.state(*args)
    b = RefState(*(v.astype(float) if isinstance(v, np.ndarray) and v.dtype != bool else v for v in args))
    gen = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(steps):
        u = gen.uniform(-1.0, 1.0, (sc.n_defenders, 3))
        omega = gen.uniform(size=1 + sc.n_attackers + sc.n_defenders) if sc.mode == "P0" else None
        a, b = peer.step(a, u, omega), reference_step(sc, b, u, omega)
        for p, q in ((a.x, b.x), (a.v, b.v), (a.s, b.s), (a.qa, b.qa), (a.qd, b.qd), (a.q0, b.q0)):
            p, q = np.asarray(p, float), np.asarray(q, float)
            worst = max(worst, float(np.max(np.abs(p - q) / (1.0 + np.abs(q)), initial=0.0)))
    return worst
