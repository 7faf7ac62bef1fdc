"""The model's constants and scalar laws (MODEL.md): what every pair kernel evaluates.

:class:`Params` derives the physics constants from a :class:`~swarm_env.sim.scenario.Scenario` in
one place (gymnax's ``EnvParams``); the functions below are the force laws and the damage kernel
as elementwise functions of distances. The batched pair evaluations of :mod:`swarm_env.sim.kernels`
and the float64 reference (:mod:`swarm_env.sim.reference`) implement exactly these laws, and the
tests check each kernel against them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .scenario import Scenario

__all__ = [
    "ERFC_CAP",
    "LOG_ZERO",
    "Params",
    "capped_erfc",
    "damage_cutoff_sq",
    "damage_kernel",
    "g_cohesion",
    "g_repulsion",
    "pair_weights",
    "saturate",
]

_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class Params:
    """Scalar constants of the physics, derived from a :class:`Scenario` in one place."""

    alpha_i: float
    d0: float
    d1_sq: float
    alpha_d: float
    s0: float
    s0_sq: float
    k_leader: float
    damping: float
    a_max: float
    r_min_sq: float
    lambda_a: float
    lambda_d: float
    kernel_a: float  # 1 / (sigma_a * sqrt 2): Phi(r^2 / sigma_a) = erfc(r^2 * kernel_a)
    kernel_d: float
    dt: float
    u_max: float
    v_max: float | None
    threshold: float

    @classmethod
    def from_scenario(cls, sc: Scenario) -> Params:
        return cls(
            alpha_i=sc.alpha_cohesion,
            d0=sc.d0,
            d1_sq=sc.d1**2,
            alpha_d=sc.alpha_repulsion,
            s0=sc.s0,
            s0_sq=sc.s0**2,
            k_leader=sc.k_leader,
            damping=sc.damping,
            a_max=sc.attacker_max_accel,
            r_min_sq=sc.r_min**2,
            lambda_a=sc.lambda_a,
            lambda_d=sc.lambda_d,
            kernel_a=1.0 / (sc.sigma_a * _SQRT2),
            kernel_d=1.0 / (sc.sigma_d * _SQRT2),
            dt=sc.dt,
            u_max=sc.defender_max_accel,
            v_max=sc.defender_max_speed,
            threshold=sc.survival_threshold,
        )


# -- scalar laws (used by the kernels below and by the tests) ---------------------------------
def g_cohesion(r: torch.Tensor, alpha: float, d0: float, d1: float, r_min: float) -> torch.Tensor:
    """g_I(r) = alpha (d0 / r^2 - 1 / r) for r < d1, else 0; r clamped at r_min. Positive repels."""
    rc = r.clamp(min=r_min)
    return torch.where(r < d1, alpha * (d0 / rc**2 - 1.0 / rc), torch.zeros_like(r))


def g_repulsion(r: torch.Tensor, alpha: float, s0: float, r_min: float) -> torch.Tensor:
    """g_d(r) = alpha (s0 / r^2 - 1 / r) for r < s0, else 0; r clamped at r_min. Purely repulsive."""
    rc = r.clamp(min=r_min)
    return torch.where(r < s0, alpha * (s0 / rc**2 - 1.0 / rc), torch.zeros_like(r))


def damage_kernel(x: torch.Tensor) -> torch.Tensor:
    """Phi(x) = erfc(x / sqrt 2): Phi(0) = 1, decreasing in x >= 0."""
    return torch.erfc(x / _SQRT2)


def damage_cutoff_sq(sigma: float, tolerance: float) -> float:
    """Squared range r_c^2 beyond which the damage kernel Phi(r^2 / sigma) is below ``tolerance``.

    Phi(r^2 / sigma) = erfc(r^2 / (sigma sqrt 2)) is decreasing in r, so with
    r_c^2 = sigma sqrt(2) erfcinv(tolerance) every pair at r >= r_c has a rate of at most
    lambda * tolerance; the neighbour path (:mod:`swarm_env.sim.kernels.neighbors`) neglects exactly those
    pairs, and its module docstring gives the resulting bound on the survival factors.
    """
    from scipy.special import erfcinv

    if not 0.0 < tolerance < 1.0:
        raise ValueError(f"tolerance must lie in (0, 1), got {tolerance!r}")
    return float(sigma * _SQRT2 * erfcinv(tolerance))


def saturate(a: torch.Tensor, a_max: float) -> torch.Tensor:
    """Scale each 3-vector of ``a`` so its norm is at most ``a_max`` (direction kept)."""
    n2 = (a * a).sum(-1, keepdim=True)
    return a * (a_max * n2.clamp(min=a_max * a_max).rsqrt())


# Phi(x) = erfc(x / sqrt 2) below the smallest normal float is a denormal, and denormal
# arithmetic is ~20x slower on CPUs. The kernel argument erfc(z) is therefore capped at z_cap,
# where erfc(z_cap) is already negligible: erfc(8) = 1.1e-29 (float32), erfc(25) = 8.3e-274
# (float64). The error this adds to any rate is at most lambda * erfc(z_cap).
ERFC_CAP = {torch.float32: 8.0, torch.float64: 25.0}


def capped_erfc(z: torch.Tensor) -> torch.Tensor:
    """erfc(z) with z capped at :data:`ERFC_CAP` (no denormals; see there)."""
    return torch.erfc(z.clamp(max=ERFC_CAP.get(z.dtype, 8.0)))


def _neg_pair_weights(r2: torch.Tensor, r_min_sq: float, cutoff_sq: float, r_zero: float) -> torch.Tensor:
    """-(r_zero / r^2 - 1 / r) / r for r^2 < cutoff_sq, else 0, with r clamped at r_min.

    Minus g(r) / r without its alpha: the sign is folded into the caller's weights (-alpha c),
    which saves a full pass over the pair matrix (negation is exact, so the forces are the same
    to the last bit).
    """
    # the cut-off as a threshold on 1/r (one fused pass; r >= cutoff gives inv = 0 and so w = 0)
    inv = torch.nn.functional.threshold(r2.clamp(min=r_min_sq).rsqrt(), cutoff_sq**-0.5, 0.0)
    inv2 = inv * inv
    return torch.addcmul(inv2, inv2, inv, value=-r_zero)


def pair_weights(r2: torch.Tensor, r_min_sq: float, cutoff_sq: float, r_zero: float) -> torch.Tensor:
    """(r_zero / r^2 - 1 / r) / r for r^2 < cutoff_sq, else 0: g(r) / r without its alpha."""
    return _neg_pair_weights(r2, r_min_sq, cutoff_sq, r_zero).neg_()


LOG_ZERO = -1e30
"""Stand-in for log 0 (no hazard): finite, so that logsumexp and its gradient stay NaN-free."""
