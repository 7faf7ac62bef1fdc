"""Monte Carlo statistics: proportions with 95 % intervals, the Rao-Blackwellised HVU survival,
paired differences, layout-level (cluster) intervals, and survival curves from rollouts.

The Rao-Blackwellised HVU survival (P0). The HVU is static and shoots nobody, and its removal
draw is its own uniform: whether it is alive changes nothing else in the engagement as long as
the controllers do not look at it. Given the realised path of everything else, its survival to
t_f is the product of its per-step factors, prod_k r_0(t_k) = exp(sum_k log r_0(t_k)), which the
simulator accumulates in ``hvu_log_q`` (:class:`~swarm_env.sim.state.SimState`). Its mean over
runs is an unbiased estimate of the HVU's survival with a variance no larger than the Bernoulli
fraction's (E[1{alive} | path] = prod r_0: conditioning never adds variance). A controller that
reacts to the HVU's death (one that reads ``hvu_q``) changes the path only after the HVU is
dead; :func:`train.evaluation.evaluate_controller` shows it a living HVU in P0, which leaves every
run's HVU outcome unchanged and keeps the estimate exact.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .state import Rollout

__all__ = [
    "SurvivalCurves", "cluster_interval", "estimator_summary", "mean_interval", "paired_difference",
    "rao_blackwell_survival", "survival_curves", "t_quantile", "wilson_interval",
]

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


def t_quantile(dof: int, level: float = 0.95) -> float:
    """The two-sided Student-t quantile for ``dof`` degrees of freedom (Z95 for large ``dof``)."""
    if dof < 1:
        raise ValueError(f"dof must be >= 1, got {dof}")
    if dof > 1000:
        return Z95
    from scipy.stats import t as student_t

    return float(student_t.ppf(0.5 + level / 2.0, dof))


def rao_blackwell_survival(hvu_log_q) -> np.ndarray:
    """Per-run Rao-Blackwellised HVU survival exp(hvu_log_q(t_f)) of P0 runs (module docstring)."""
    x = hvu_log_q.detach().cpu().double().numpy() if isinstance(hvu_log_q, torch.Tensor) else np.asarray(hvu_log_q, float)
    return np.exp(x)


def _groups(values: np.ndarray, clusters) -> tuple[np.ndarray, np.ndarray]:
    """(cluster means, cluster sizes) of ``values`` grouped by the labels ``clusters``."""
    labels = np.asarray(clusters)
    if labels.shape != values.shape:
        raise ValueError(f"clusters: expected one label per value ({values.shape}), got {labels.shape}")
    _, inv = np.unique(labels, return_inverse=True)
    sizes = np.bincount(inv).astype(float)
    return np.bincount(inv, weights=values) / sizes, sizes


def cluster_interval(values, clusters, level: float = 0.95) -> dict[str, float]:
    """Mean of per-cluster means with a Student-t interval over the clusters (layouts as the random
    effect: the interval covers the mean over the layout distribution, not over these layouts only).

    Returns ``{"mean", "lo", "hi", "clusters", "se"}``; with one cluster the interval collapses.
    """
    x = np.asarray(values, dtype=float).ravel()
    means, _ = _groups(x, np.asarray(clusters).ravel())
    k = means.size
    m = float(means.mean())
    if k < 2:
        return {"mean": m, "lo": m, "hi": m, "clusters": k, "se": 0.0}
    se = float(means.std(ddof=1)) / math.sqrt(k)
    half = t_quantile(k - 1, level) * se
    return {"mean": m, "lo": m - half, "hi": m + half, "clusters": k, "se": se}


def paired_difference(a, b, clusters=None, level: float = 0.95) -> dict[str, float]:
    """The mean of ``a - b`` over paired runs (same layout, same P0 draws) with its interval.

    Without ``clusters``: a normal interval over the runs (the runs are the units). With
    ``clusters`` (a layout label per run): the mean of the per-layout mean differences with a
    Student-t interval over the layouts (:func:`cluster_interval`), the one to quote when layouts
    are drawn from a task distribution. Returns ``{"mean", "lo", "hi", "n", "se"}`` (+ ``clusters``).
    """
    x, y = np.asarray(a, dtype=float).ravel(), np.asarray(b, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"paired_difference: a and b must be paired run for run, got {x.shape} and {y.shape}")
    if x.size == 0:
        raise ValueError("paired_difference: no runs")
    d = x - y
    if clusters is not None:
        out = cluster_interval(d, clusters, level)
        out["n"] = int(d.size)
        return out
    m = float(d.mean())
    if d.size < 2:
        return {"mean": m, "lo": m, "hi": m, "n": 1, "se": 0.0}
    se = float(d.std(ddof=1)) / math.sqrt(d.size)
    z = t_quantile(d.size - 1, level)
    return {"mean": m, "lo": m - z * se, "hi": m + z * se, "n": int(d.size), "se": se}


def estimator_summary(alive, rb, clusters=None) -> dict[str, object]:
    """Both HVU survival estimators of the same P0 runs side by side.

    Args:
        alive: per-run 0/1 HVU flags at t_f (the Bernoulli estimator's samples).
        rb: per-run conditional survivals exp(hvu_log_q(t_f)) (:func:`rao_blackwell_survival`).
        clusters: optional layout label per run: adds the layout-level intervals.

    Returns:
        ``bernoulli`` (Wilson interval over runs) and ``rao_blackwell`` (normal interval over
        runs), each ``{"mean", "lo", "hi"}``; ``variance`` per run of each (ddof 1) and
        ``width_ratio`` (RB interval width / Bernoulli normal interval width on the same runs;
        < 1: the RB estimate is tighter); with ``clusters``, ``bernoulli_layouts`` and
        ``rao_blackwell_layouts`` (:func:`cluster_interval`).
    """
    h = np.asarray(alive, dtype=float).ravel()
    z = np.asarray(rb, dtype=float).ravel()
    if h.shape != z.shape or h.size == 0:
        raise ValueError(f"estimator_summary: alive and rb must be the same runs, got {h.shape} and {z.shape}")
    n = h.size
    k = float(h.sum())
    lo, hi = wilson_interval(k, n)
    m, zlo, zhi = mean_interval(z)
    var_h = float(h.var(ddof=1)) if n > 1 else 0.0
    var_z = float(z.var(ddof=1)) if n > 1 else 0.0
    out: dict[str, object] = {
        "bernoulli": {"mean": k / n, "lo": lo, "hi": hi},
        "rao_blackwell": {"mean": m, "lo": max(0.0, zlo), "hi": min(1.0, zhi)},
        "variance": {"bernoulli": var_h, "rao_blackwell": var_z},
        "width_ratio": (math.sqrt(var_z / var_h) if var_h > 0 else None),
        "runs": n,
    }
    if clusters is not None:
        out["bernoulli_layouts"] = cluster_interval(h, clusters)
        out["rao_blackwell_layouts"] = cluster_interval(z, clusters)
    return out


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
