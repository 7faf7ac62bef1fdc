"""Exact hazards in log space: the gradient-based optimisers' objective (no cap, no floor).

The pair kernels cap the damage kernel for speed: beyond the cap every pair contributes the same
floor and its gradient is exactly zero. Where the objective must keep a gradient however far the
pairs are (the HVU already "safe in the model", defenders far from the swarm), the hazards are
computed in log space instead: log Phi(x) = log 2 + log_ndtr(-x) is finite and smooth far into
the tail (log_ndtr(-x) ~ -x^2 / 2), so no term underflows and none is floored.
"""

from __future__ import annotations

import math

import torch

from ..model import LOG_ZERO, Params

__all__ = ["log1mexp_of_log", "log_hazards", "log_pair_hazard"]



def log_pair_hazard(log_w: torch.Tensor, z: torch.Tensor, max_rate_dt: float = 1.0) -> torch.Tensor:
    """log(-log(1 - t)) with t = exp(log_w) erfc(z): the log hazard of one pair over one step.

    ``log_w`` is log(lambda e dt) (LOG_ZERO where the shooter's weight e is 0), ``z`` the
    kernel's erfc argument |r|^2 / (sigma sqrt 2), so that t = lambda e dt Phi(|r|^2 / sigma).
    log erfc(z) = log erfcx(z) - z^2 is finite and smooth for every z >= 0 (no underflow, no
    floor). -log(1 - t) / t = 1 + t/2 + t^2/3 + ... gives log(-log(1 - t)) = log t + t/2 +
    5 t^2/24 + t^3/8 + O(t^4) (error below 1e-9 for t <= 0.01); above that the closed form.
    ``max_rate_dt`` (lambda dt, a bound on t) skips the closed form when the series suffices.
    The gradient never vanishes where t > 0 and is zero (not NaN) where t = 0.
    """
    log_t = log_w + torch.log(torch.special.erfcx(z)) - z * z
    t = log_t.clamp(min=-80.0).exp()  # the series' correction only; clamped: no denormals
    series = log_t + t * (0.5 + t * (5.0 / 24.0 + t * 0.125))
    if max_rate_dt <= 0.01:
        return series.clamp(min=LOG_ZERO)
    small = t < 0.01
    big = torch.log(-torch.log1p(-torch.where(small, 0.01, t).clamp(max=1.0 - 1e-12)))
    return torch.where(small, series, big).clamp(min=LOG_ZERO)


def _log_weight(e: torch.Tensor, rate_dt: float) -> torch.Tensor:
    """log(rate_dt * e), LOG_ZERO where e <= 0 (a gradient of 0 there, not inf * 0)."""
    pos = e > 0
    return torch.where(pos, torch.log(torch.where(pos, e, 1.0)) + math.log(rate_dt), LOG_ZERO)


def log_hazards(p: Params, x: torch.Tensor, s: torch.Tensor, h: torch.Tensor, e_att: torch.Tensor,
                e_def: torch.Tensor, attackers: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Log of the hazard increments of one step, exactly, for every distance (no cap, no floor).

    The HVU's hazard over the step is -sum_i log(1 - d_hvu_i e_i dt) and attacker i's is
    -sum_k log(1 - d_att_ik e_k dt) (MODEL.md, Attrition): the negatives of the log-factors the
    forward kernel accumulates, here as logs of sums of per-pair logs
    (:func:`log_pair_hazard`, ``logsumexp`` over the shooters).

    Args:
        p: physics constants; x (B, N, 3), s (B, M, 3), h (B, 3): positions at t_k.
        e_att (B, N), e_def (B, M): shooter weights e (the mode's rule); 0 means "does not fire".
        attackers: also the attackers' increments (one pass over the (B, N, M) pairs).

    Returns:
        (log_hvu (B,), log_att (B, N) or None): log of the HVU's and of each attacker's hazard
        increment (LOG_ZERO where it is zero).
    """
    hx = x - h[:, None, :]
    l_hvu = log_pair_hazard(_log_weight(e_att, p.lambda_a * p.dt), (hx * hx).sum(-1) * p.kernel_a, p.lambda_a * p.dt)
    log_hvu = torch.logsumexp(l_hvu, -1).clamp(min=LOG_ZERO)
    if not attackers:
        return log_hvu, None
    if s.shape[1] == 0:
        return log_hvu, torch.full_like(l_hvu, LOG_ZERO)
    d = x[:, :, None, :] - s[:, None, :, :]  # the differences themselves: no cancellation however far
    r2 = (d * d).sum(-1)
    l_att = log_pair_hazard(_log_weight(e_def, p.lambda_d * p.dt)[:, None, :], r2 * p.kernel_d, p.lambda_d * p.dt)
    return log_hvu, torch.logsumexp(l_att, -1).clamp(min=LOG_ZERO)


def log1mexp_of_log(log_h: torch.Tensor) -> torch.Tensor:
    """log(1 - exp(-H)) from log H, stably for every H > 0 (log of a destruction probability).

    Three ranges: H < 1e-4, log H - H/2 (no underflow however small H is); H < ln 2,
    log(-expm1(-H)); above, log1p(-exp(-H)) (Maechler's recipe).
    """
    h = log_h.exp()
    tiny = h < 1e-4
    mid = torch.log(-torch.expm1(-torch.where(tiny, 1e-4, h)))
    big = torch.log1p(-torch.exp(-torch.where(h < math.log(2.0), math.log(2.0), h)))
    return torch.where(tiny, log_h - 0.5 * h, torch.where(h < math.log(2.0), mid, big))
