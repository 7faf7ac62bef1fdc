"""Monte Carlo statistics: proportions with 95 % intervals and survival curves from rollouts."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .state import Rollout

__all__ = ["SurvivalCurves", "mean_interval", "survival_curves", "wilson_interval"]

Z95 = 1.959963984540054


def wilson_interval(successes: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (good at p near 0 or 1, unlike Wald)."""
    if n <= 0:
        raise ValueError("n must be positive")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo, hi = centre - half, centre + half
    # at p = 0 (p = 1) the bound is 0 (1) exactly; rounding leaves e.g. 1.7e-18: clip it
    return (0.0 if lo < 1e-12 else lo), (1.0 if hi > 1.0 - 1e-12 else hi)


def mean_interval(samples: np.ndarray, z: float = Z95) -> tuple[float, float, float]:
    """Mean and normal-approximation 95 % interval of per-run values (e.g. attackers destroyed)."""
    x = np.asarray(samples, dtype=float)
    m = float(x.mean())
    if x.size < 2:
        return m, m, m
    half = z * float(x.std(ddof=1)) / math.sqrt(x.size)
    lo, hi = m - half, m + half
    if x.min() >= 0:  # a non-negative quantity (a count): its mean's interval stays >= 0
        lo = max(lo, 0.0)
    return m, lo, hi


@dataclass
class SurvivalCurves:
    """Mean survival against time, averaged over engagements (and agents).

    For P0 each mean is the fraction alive over the realisations and ``*_lo`` / ``*_hi`` give its
    95 % band (Wilson for the HVU, normal approximation over runs for the swarm means); for the
    deterministic modes with one engagement the bands equal the mean.
    """

    t: np.ndarray
    hvu: np.ndarray
    attackers: np.ndarray
    defenders: np.ndarray
    hvu_lo: np.ndarray
    hvu_hi: np.ndarray
    attackers_lo: np.ndarray
    attackers_hi: np.ndarray
    defenders_lo: np.ndarray
    defenders_hi: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}


def _band(per_run: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """per_run: (T, R). Mean over runs and a normal-approximation 95 % band."""
    m = per_run.mean(1)
    r = per_run.shape[1]
    if r < 2:
        return m, m, m
    half = Z95 * per_run.std(1, ddof=1) / math.sqrt(r)
    return m, np.clip(m - half, 0, 1), np.clip(m + half, 0, 1)


def survival_curves(hist: Rollout) -> SurvivalCurves:
    """Curves of mean Q (fraction alive in P0) of attackers, defenders and the HVU."""
    t = hist.t.detach().cpu().double().numpy()
    hvu = hist.hvu_q.detach().cpu().double().numpy()  # (T, B)
    att = hist.attacker_q.detach().cpu().double().mean(-1).numpy()  # (T, B)
    dfd = hist.defender_q.detach().cpu().double()
    dfd = (dfd.mean(-1) if dfd.shape[-1] else torch.zeros(dfd.shape[:2], dtype=torch.float64)).numpy()
    r = hvu.shape[1]
    h_m = hvu.mean(1)
    if r > 1:
        lo_hi = np.array([wilson_interval(float(p) * r, r) for p in h_m])
        h_lo, h_hi = lo_hi[:, 0], lo_hi[:, 1]
    else:
        h_lo = h_hi = h_m
    a_m, a_lo, a_hi = _band(att)
    d_m, d_lo, d_hi = _band(dfd)
    return SurvivalCurves(t, h_m, a_m, d_m, h_lo, h_hi, a_lo, a_hi, d_lo, d_hi)
