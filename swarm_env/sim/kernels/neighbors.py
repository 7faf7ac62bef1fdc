"""Neighbour-limited pairwise evaluation: cost and memory linear in N + M at constant density.

Every pair interaction of MODEL.md has a finite range, or a range beyond which it is negligible:

* cohesion g_I vanishes for r >= d1, the defender repulsion g_d for r >= s0 (exactly);
* the damage kernel Phi(r^2 / sigma) = erfc(r^2 / (sigma sqrt 2)) is at most ``tol`` for
  r^2 >= r_c^2 = sigma sqrt(2) erfcinv(tol) (:func:`swarm_env.sim.model.damage_cutoff_sq`).

So only pairs closer than a cut-off need to be formed: r_aa = d1 for attacker-attacker pairs and
r_ad = max(s0, r_c(sigma_a), r_c(sigma_d)) for attacker-defender pairs. They are found with cell
lists, batched over engagements and vectorised in torch (no Python loop over agents or cells):

1. under ``no_grad``: integer cell coordinates ``floor((x - lo) / cell)`` (cell = (r + skin) /
   ``CELLS_PER_CUTOFF``), one int64 key per agent that also encodes its engagement, a sort by key;
2. for each query agent and each surrounding cell of the stencil (the "forward" half of it for
   the symmetric attacker-attacker pairs), the run of sorted agents in that cell via
   ``searchsorted``; the runs are expanded into candidate pairs (exactly, no padding), in
   chunks of bounded size, and kept when closer than r + skin;
3. with gradients: positions and weights are gathered into the cell order, the pair laws of
   :mod:`swarm_env.sim.model` are applied to the listed pairs with the exact cut-off tests, and
   the sums are scattered back with out-of-place ``index_add`` (differentiable in the
   positions and in the weights c and e).

Verlet lists: the pair lists are built with the range r + ``skin`` and kept (in a
:class:`NeighborLists` cache, one per :class:`~swarm_env.sim.simulator.Simulator`) until some agent
has moved more than skin / 2 from where it was at the build; until then every pair closer than
r is in the list, so the result is the same as with a fresh build. The displacement check is
O(N + M) per evaluation.

At constant density each agent has O(1) candidates, so the work and memory per engagement grow
linearly with N + M (plus the O((N + M) log(N + M)) sort of a rebuild). The results equal the
all-pairs path of :func:`swarm_env.sim.kernels.evaluate_all_pairs` for the forces (up to float
rounding: differences are formed directly here, in the Gram form there) and to the kernel
tolerance for the attrition log-factors.

Error bound of the kernel cut-off: every neglected attacker-defender pair has r >= r_c, so
Phi <= tol, its neglected rate is at most lambda * tol (lambda_d for the rate on the attacker,
lambda_a for the rate on the defender), and its neglected log-factor is
``-log1p(-lambda Phi e dt) <= lambda tol dt / (1 - lambda dt)`` (e <= 1). Per step the log of a
survival factor is off by at most ``n_far * lambda * tol * dt / (1 - lambda dt)``, where n_far
(<= M for an attacker, <= N for a defender) counts the neglected enemies, and the factor itself
(in [0, 1]) by at most the same amount (|e^a - e^b| <= |a - b| for a, b <= 0). Over T steps the
errors of log Q add: ``|log Q(t_f) - log Q_all_pairs(t_f)| <= T * n_far * lambda * tol * dt /
(1 - lambda dt)`` along the same trajectory. For example tol = 1e-6, lambda_d = 0.1, dt = 0.05,
M = 2500, T = 1200 bounds an attacker's log Q by 1.5e-2; in practice it is far smaller because
nearly all far pairs are far beyond r_c, where Phi is ~0. The HVU damage is not cut: it is O(N)
already and computed exactly as in the all-pairs path. The forces are not approximated at all.
"""

from __future__ import annotations

import itertools
import math

import torch

from ..model import Params, capped_erfc, damage_cutoff_sq, pair_weights
from .shared import Evaluation

__all__ = [
    "CELLS_PER_CUTOFF",
    "DEFAULT_SKIN",
    "NeighborLists",
    "attacker_attacker_pairs",
    "cross_pairs",
    "evaluate_neighbors",
    "interaction_cutoffs",
]

DEFAULT_SKIN = 1.0
"""Verlet skin (length units): lists hold pairs closer than r + skin, kept until a move > skin/2."""
CELLS_PER_CUTOFF = 2
"""Cells per (r + skin): 2 searches a 5^3 stencil of half-size cells (fewer candidates than 3^3)."""
_CHUNK = 1 << 21  # candidate pairs expanded at once (bounds the memory of a build)
_MAX_KEY = 1 << 62
_SLACK = 1.0 + 1e-6  # list ranges are widened by this factor; the exact tests decide at the boundary


def interaction_cutoffs(p: Params, kernel_tolerance: float) -> tuple[float, float]:
    """(attacker-attacker, attacker-defender) interaction ranges of the neighbour path.

    The first is d1 (cohesion); the second the largest of s0 (repulsion) and the two damage
    kernel cut-offs r_c(sigma_a, tol), r_c(sigma_d, tol).
    """
    sigma_a = 1.0 / (p.kernel_a * math.sqrt(2.0))
    sigma_d = 1.0 / (p.kernel_d * math.sqrt(2.0))
    rc_sq = max(p.s0_sq, damage_cutoff_sq(sigma_a, kernel_tolerance), damage_cutoff_sq(sigma_d, kernel_tolerance))
    return math.sqrt(p.d1_sq), math.sqrt(rc_sq)


# -- cell lists ---------------------------------------------------------------------------------
def _stencil(sub: int, half: bool) -> list[tuple[int, int, int]]:
    """Cell offsets that can hold a point within ``sub`` cells of a point in cell (0, 0, 0)."""
    rng = range(-sub, sub + 1)
    out = [d for d in itertools.product(rng, rng, rng) if sum(max(abs(v) - 1, 0) ** 2 for v in d) < sub * sub]
    if half:  # every unordered pair of cells once: the cell itself and the lexicographically positive half
        out = [d for d in out if d >= (0, 0, 0)]
    return out


def _grid(points: list[torch.Tensor], anchor: torch.Tensor, cell: float, margin: int):
    """Integer cell coordinates of several (B, K, 3) point sets on one grid per engagement.

    The grid of engagement b starts ``margin`` cells below the lower corner lo_b of ``anchor``
    (B, K0, 3), whose points therefore lie in cells ``[margin, dims - 1 - margin]`` of each axis,
    so that stencil offsets up to ``margin`` never leave the grid. Other points are clamped into
    that range; a point that had to be moved lies more than ``margin`` cells from every anchor
    point and is flagged invalid. Returns the coordinates, the validity flags and the int64
    strides of the key ``b * s0 + cx * s1 + cy * s2 + cz``.
    """
    b = anchor.shape[0]
    lo = anchor.amin(1, keepdim=True)
    extent = float((anchor.amax(1, keepdim=True) - lo).amax())
    # keep every key below 2^62: at most `cap` cells along an axis (a coarser grid stays correct)
    cap = max(8, int((_MAX_KEY / max(1, b)) ** (1.0 / 3.0)) - 4 * margin - 4)
    cell = max(cell, extent / cap, 1e-12)
    dims = int(extent / cell) + 1 + 4 * margin
    coords, valid = [], []
    for pts in points:
        c = torch.floor((pts - lo) / cell).to(torch.int64) + 2 * margin
        cc = c.clamp(margin, dims - 1 - margin)
        coords.append(cc)
        valid.append((cc == c).all(-1))
    return coords, valid, (dims**3, dims * dims, dims, 1)


def _keys(c: torch.Tensor, strides) -> torch.Tensor:
    b = torch.arange(c.shape[0], device=c.device, dtype=torch.int64)[:, None]
    return (b * strides[0] + c[..., 0] * strides[1] + c[..., 1] * strides[2] + c[..., 2] * strides[3]).flatten()


def _candidates(query_keys, offsets, sorted_keys, own_cell: bool):
    """Yield chunks of candidate pairs (query index, sorted target index) from the cell stencil.

    With ``own_cell`` (symmetric pairs, queries = the sorted targets themselves, offset 0 first)
    only targets after the query are taken in its own cell.
    """
    n_off = offsets.numel()
    q = (query_keys[:, None] + offsets[None, :]).flatten()
    start = torch.searchsorted(sorted_keys, q)
    count = torch.searchsorted(sorted_keys, q, right=True) - start
    if own_cell:  # offset 0 of query a (a sorted target itself): only targets a+1, a+2, ...
        s0 = start[::n_off]
        own = torch.arange(query_keys.numel(), device=q.device) + 1
        count[::n_off] = count[::n_off] - (own - s0)
        start[::n_off] = own
    ends = torch.cumsum(count, 0)
    total = int(ends[-1]) if ends.numel() else 0
    first = ends - count
    # chunk the segments so that each expansion holds about _CHUNK candidates
    bounds = torch.searchsorted(ends, torch.arange(_CHUNK, total + _CHUNK, _CHUNK, device=q.device)).tolist()
    lo = 0
    for hi in bounds:
        hi = min(hi + 1, q.numel())
        if hi <= lo:
            continue
        cnt = count[lo:hi]
        seg = torch.repeat_interleave(torch.arange(lo, hi, device=q.device), cnt)
        pos = start[seg] + (torch.arange(seg.numel(), device=q.device) + (first[lo] - first[seg]))
        yield torch.div(seg, n_off, rounding_mode="floor"), pos
        lo = hi


def _close(a: torch.Tensor, b: torch.Tensor, ia: torch.Tensor, ib: torch.Tensor, cutoff: float):
    d = a.index_select(0, ia) - b.index_select(0, ib)
    keep = ((d * d).sum(-1) < cutoff * cutoff).nonzero().squeeze(1)
    return ia.index_select(0, keep), ib.index_select(0, keep)


@torch.no_grad()
def attacker_attacker_pairs(x: torch.Tensor, cutoff: float, sub: int = CELLS_PER_CUTOFF):
    """Cell order and unordered attacker pairs closer than ``cutoff``, for all engagements.

    Returns ``(order, i, j)``: ``order`` (B * N,) sorts the flat attackers ``x.reshape(-1, 3)``
    by cell; ``i < j`` index the sorted attackers (each unordered pair once, i.e. flat pair
    ``(order[i], order[j])``).
    """
    (c,), _, strides = _grid([x], x, cutoff / sub, margin=sub)
    sorted_keys, order = torch.sort(_keys(c, strides))
    xs = x.reshape(-1, 3).index_select(0, order)
    offsets = torch.tensor([dx * strides[1] + dy * strides[2] + dz * strides[3] for dx, dy, dz in _stencil(sub, True)],
                           dtype=torch.int64, device=x.device)
    parts = [_close(xs, xs, i, j, cutoff) for i, j in _candidates(sorted_keys, offsets, sorted_keys, own_cell=True)]
    i, j = (torch.cat(v) for v in zip(*parts)) if parts else (order[:0], order[:0])
    return order, i, j


@torch.no_grad()
def cross_pairs(x: torch.Tensor, s: torch.Tensor, cutoff: float, sub: int = CELLS_PER_CUTOFF):
    """Attacker-defender pairs closer than ``cutoff``: ``(i, k)`` flat attacker and defender indices."""
    (cx, cs), (_, valid), strides = _grid([x, s], x, cutoff / sub, margin=sub)
    sorted_keys, order = torch.sort(_keys(cx, strides))
    near = valid.flatten().nonzero().squeeze(1)  # defenders that can have an attacker in range
    qk = _keys(cs, strides).index_select(0, near)
    offsets = torch.tensor([dx * strides[1] + dy * strides[2] + dz * strides[3] for dx, dy, dz in _stencil(sub, False)],
                           dtype=torch.int64, device=x.device)
    xs = x.reshape(-1, 3).index_select(0, order)
    sn = s.reshape(-1, 3).index_select(0, near)
    parts = [_close(sn, xs, k, i, cutoff) for k, i in _candidates(qk, offsets, sorted_keys, own_cell=False)]
    k, i = (torch.cat(v) for v in zip(*parts)) if parts else (near[:0], near[:0])
    return order.index_select(0, i), near.index_select(0, k)


class NeighborLists:
    """Verlet-list cache of the neighbour path: pair lists reused while nobody moved > skin / 2.

    One instance per simulator (the :class:`~swarm_env.sim.simulator.Simulator` owns one); it is
    keyed on nothing but the positions it was built from, so any change of batch, device,
    cut-off or a jump of the positions (reset, ``set_state``) triggers a rebuild.

    Attributes:
        builds: number of (re)builds so far; evaluations: number of lookups.
    """

    def __init__(self, skin: float = DEFAULT_SKIN) -> None:
        if not skin >= 0.0:
            raise ValueError(f"skin must be >= 0, got {skin!r}")
        self.skin = float(skin)
        self.builds = 0
        self.evaluations = 0
        self._key = None
        self._ref: tuple[torch.Tensor, torch.Tensor] | None = None
        self._lists = None
        self._subs: dict[int, NeighborLists] = {}

    def sub(self, i: int) -> NeighborLists:
        """The cache of engagement chunk ``i`` (large batches are evaluated in chunks)."""
        if i not in self._subs:
            self._subs[i] = NeighborLists(self.skin)
        return self._subs[i]

    @torch.no_grad()
    def lists(self, x: torch.Tensor, s: torch.Tensor, r_aa: float, r_ad: float):
        """``(order, inverse, aa_i, aa_j, ad_i, ad_k)`` for the configuration (x, s).

        ``order`` sorts the flat attackers by cell and ``inverse`` undoes it; ``aa_i < aa_j``
        index the sorted attackers, ``ad_i`` (sorted attackers) and ``ad_k`` (flat defenders) the
        attacker-defender pairs. Every pair closer than r_aa (r_ad) is listed.
        """
        self.evaluations += 1
        key = (x.shape, s.shape, x.device, x.dtype, r_aa, r_ad)
        if self._key == key and self._ref is not None and self.skin > 0:
            lim = (0.5 * self.skin) ** 2
            dx = ((x - self._ref[0]) ** 2).sum(-1).amax() if x.numel() else x.new_zeros(())
            ds = ((s - self._ref[1]) ** 2).sum(-1).amax() if s.numel() else s.new_zeros(())
            if bool(torch.maximum(dx, ds) <= lim):
                return self._lists
        self._lists = _build(x, s, (r_aa + self.skin) * _SLACK, (r_ad + self.skin) * _SLACK)
        self._ref = (x.clone(), s.clone())
        self._key = key
        self.builds += 1
        return self._lists


def _build(x: torch.Tensor, s: torch.Tensor, r_aa: float, r_ad: float):
    order, aa_i, aa_j = attacker_attacker_pairs(x, r_aa)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel(), device=order.device)
    if s.shape[1]:
        ad_i, ad_k = cross_pairs(x, s, r_ad)
        ad_i = inverse.index_select(0, ad_i)
    else:
        ad_i = ad_k = order[:0]
    return order, inverse, aa_i, aa_j, ad_i, ad_k


def evaluate_neighbors(
    p: Params,
    x: torch.Tensor,
    s: torch.Tensor,
    h: torch.Tensor,
    c_att: torch.Tensor,
    c_def: torch.Tensor,
    e_att: torch.Tensor,
    e_def: torch.Tensor,
    kernel_tolerance: float = 1e-6,
    cache: NeighborLists | None = None,
) -> Evaluation:
    """Forces and attrition log-factors of one configuration from the pairs within the cut-offs.

    Same arguments and result as :func:`swarm_env.sim.kernels.evaluate_all_pairs`, plus the kernel
    tolerance (see the module docstring for the error bound it puts on the log-factors) and a
    :class:`NeighborLists` cache (without one the lists are built afresh, with no skin).
    """
    b, n, _ = x.shape
    m = s.shape[1]
    r_aa, r_ad = interaction_cutoffs(p, kernel_tolerance)
    if cache is None:
        order, inverse, aa_i, aa_j, ad_i, ad_k = _build(x.detach(), s.detach(), r_aa * _SLACK, r_ad * _SLACK)
    else:
        order, inverse, aa_i, aa_j, ad_i, ad_k = cache.lists(x.detach(), s.detach(), r_aa, r_ad)

    # attackers in cell order (cache friendly gathers); cohesion over the unordered pairs:
    # i gets c_j g / r (x_i - x_j), j gets c_i g / r (x_j - x_i)
    xs = x.reshape(b * n, 3).index_select(0, order)
    cs = (p.alpha_i * c_att).reshape(-1).index_select(0, order)
    d = xs.index_select(0, aa_i) - xs.index_select(0, aa_j)
    w = pair_weights((d * d).sum(-1), p.r_min_sq, p.d1_sq, p.d0)
    force = (torch.zeros_like(xs)
             .index_add(0, aa_i, d * (w * cs.index_select(0, aa_j))[:, None])
             .index_add(0, aa_j, d * (-w * cs.index_select(0, aa_i))[:, None]))

    if m:  # attacker-defender pairs: repulsion and both damage rates
        sf = s.reshape(b * m, 3)
        d = xs.index_select(0, ad_i) - sf.index_select(0, ad_k)
        r2 = (d * d).sum(-1)
        w = pair_weights(r2, p.r_min_sq, p.s0_sq, p.s0) * (p.alpha_d * c_def).reshape(-1).index_select(0, ad_k)
        force = force.index_add(0, ad_i, d * w[:, None])
        ea = e_att.reshape(-1).index_select(0, order)
        la = torch.log1p(capped_erfc(r2 * p.kernel_d) * (-(p.lambda_d * p.dt) * e_def.reshape(-1).index_select(0, ad_k)))
        ld = torch.log1p(capped_erfc(r2 * p.kernel_a) * (-(p.lambda_a * p.dt) * ea.index_select(0, ad_i)))
        log_att = x.new_zeros(b * n).index_add(0, ad_i, la).index_select(0, inverse).view(b, n)
        log_def = x.new_zeros(b * m).index_add(0, ad_k, ld).view(b, m)
    else:
        log_att, log_def = x.new_zeros(b, n), s.new_zeros(b, 0)
    force = force.index_select(0, inverse).view(b, n, 3)

    # leader pull K h_i / |h_i| and HVU damage (O(N): as in the all-pairs path)
    hx = h[:, None, :] - x
    rh2 = (hx * hx).sum(-1)
    force = force + hx * (p.k_leader * rh2.clamp(min=p.r_min_sq).rsqrt())[..., None]
    log_hvu = torch.log1p(capped_erfc(rh2 * p.kernel_a) * (-(p.lambda_a * p.dt) * e_att)).sum(-1)
    return Evaluation(force, log_att, log_def, log_hvu)
