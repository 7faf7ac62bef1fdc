"""The all-pairs kernel in torch: eager with a hand-written backward, and a traced functional copy.

Pair sums use the Gram form ``|x_i - x_j|^2 = |x_i|^2 + |x_j|^2 - 2 x_i . x_j`` and
``sum_j w_ij (x_i - x_j) = x_i sum_j w_ij - (W x)_i`` so that only scalar (B, N, N) pair
matrices are formed (never (B, N, N, 3) difference vectors), in engagement chunks sized to stay
in cache. Coordinates are centred on each engagement's swarm centroid first (the forces are
translation invariant), which keeps the float32 rounding of the Gram form near 1e-5 in r^2 for
swarms of radius ~10; use float64 where more is needed.

Two versions of the same formulas: :func:`evaluate` (eager, pair-sized temporaries in reused
scratch buffers, :class:`PairKernel` with its backward written out) and :func:`evaluate_traced`
(out of place, masks as ``torch.where``: what ``torch.compile`` traces into one graph and
autograd differentiates). This is the fallback where the native kernel
(:mod:`swarm_env.sim.kernels.native`) is unavailable, and the reference the tests compare it with.
"""

from __future__ import annotations

import math
import threading

import torch

from ..model import ERFC_CAP, Params
from .shared import Evaluation

__all__ = ["CHUNK_ELEMENTS_PER_THREAD", "GRAM_ERROR_BOUND", "PairKernel", "chunk_size", "evaluate", "evaluate_traced",
           "forward", "forward_traced", "needs_differences", "release_scratch", "squared_distances"]

# Elements of one (chunk, N, N + M) pair block per torch thread. Measured (paper_100v25, P2, float32,
# B = 1024, benchmarks/bench_sim.py's state, 2-core AMD EPYC with 512 KB L2 per core and a shared
# 32 MB L3): 1 thread is fastest at 0.8-1.0M elements per chunk (64-83 engagements; 32 and 256 are
# 10-15 % slower, 4-16 up to 4x slower: the ~100 operator calls per chunk then dominate); 2 threads
# at 1.6-6M (128-512 engagements), 15 % faster than at 1M. The block is far larger than L2, so this
# is a measured optimum between per-call overhead and L3 traffic, not a cache size.
CHUNK_ELEMENTS_PER_THREAD = 1 << 20


def chunk_size(n: int, m: int) -> int:
    """Engagements per chunk of the all-pairs kernel (see :data:`CHUNK_ELEMENTS_PER_THREAD`)."""
    return max(1, CHUNK_ELEMENTS_PER_THREAD * max(1, torch.get_num_threads()) // max(1, n * (n + m)))


def evaluate(p: Params, x, s, h, c_att, c_def, e_att, e_def) -> Evaluation:
    """The torch kernel on one chunk: :func:`forward`, through :class:`PairKernel` when a gradient is
    needed (its hand-written backward saves three pair arrays instead of autograd's dozens); inside a
    compiled caller, :func:`evaluate_traced` (``out=`` into strided views breaks the graph)."""
    args = (x, s, h, c_att, c_def, e_att, e_def)
    if torch.compiler.is_compiling():
        return evaluate_traced(p, *args)
    if x.numel() and needs_differences(x, s, h):  # a point far from the rest: no Gram form (autograd differentiates)
        return Evaluation(*forward_traced(p, *args, differences=True))
    if torch.is_grad_enabled() and any(t.requires_grad for t in args):
        return Evaluation(*PairKernel.apply(p, *args))
    with torch.no_grad():
        return Evaluation(*forward(p, *args)[0])


# The Gram form's rounding error in r^2 is about 4 eps scale^2, scale the largest coordinate after
# centring on the swarm: below this bound (scale ~ 320 in float32, 7.5e6 in float64; an engagement
# spans ~100) it is far below every length of the model; above it (a straggler far from the swarm)
# :func:`evaluate` forms the differences directly.
GRAM_ERROR_BOUND = 0.05


def needs_differences(x, s, h) -> bool:
    """Whether the Gram form would lose the squared distances of this chunk to cancellation."""
    centre = x.mean(1, keepdim=True)
    scale = torch.maximum((x - centre).abs().amax(), (h[:, None, :] - centre).abs().amax())
    if s.numel():
        scale = torch.maximum(scale, (s - centre).abs().amax())
    return bool(4.0 * torch.finfo(x.dtype).eps * scale * scale > GRAM_ERROR_BOUND)


def evaluate_traced(p: Params, x, s, h, c_att, c_def, e_att, e_def) -> Evaluation:
    """The all-pairs kernel on one chunk for ``torch.compile``: :func:`forward_traced`, which Dynamo
    traces into one graph (the eager kernel's ``out=`` arguments into strided views are graph breaks)
    and autograd differentiates."""
    return Evaluation(*forward_traced(p, x, s, h, c_att, c_def, e_att, e_def))

# Reusable scratch buffers for the kernel's pair-sized temporaries (CPU only). A fresh (chunk, N, K)
# tensor is a multi-megabyte allocation whose first writes can miss the caches and fault pages in
# (``x * x`` into a fresh 4 MB tensor: 0.72 ms, into a reused one: 0.19 ms, in isolation on the
# 2-core machine we measured); inside the kernel glibc mostly hands the same blocks back, and the
# buffers gained 0-10 % (A/B in one process). Each slot is one flat buffer per thread and dtype,
# grown to the largest chunk seen and kept for the process (a few tens of MB at the default chunk
# size; :func:`release_scratch` frees them). Nothing that leaves the kernel (outputs, tensors saved
# for the backward) lives in a scratch buffer.
class _ScratchBuffers(threading.local):
    def __init__(self) -> None:
        self.flat: dict = {}


_SCRATCH = _ScratchBuffers()


def _scratch(slot: str, shape, like: torch.Tensor) -> torch.Tensor:
    """An uninitialised ``like``-typed tensor of ``shape`` in scratch slot ``slot`` (fresh off the CPU)."""
    if like.device.type != "cpu" or torch.compiler.is_compiling():
        return like.new_empty(shape)
    numel = math.prod(shape)
    key = (slot, like.dtype)
    buf = _SCRATCH.flat.get(key)
    if buf is None or buf.numel() < numel:
        buf = _SCRATCH.flat[key] = like.new_empty(numel)
    return buf[:numel].view(shape)


def release_scratch() -> None:
    """Free the kernel's scratch buffers of this thread (they are allocated again when needed)."""
    _SCRATCH.flat.clear()


# One pass structure for every pair term. The "others" of attacker i are the K = N + M + 1 points
# y = [attackers, defenders, HVU] (centred on the swarm): one (chunk, N, K) matrix of squared
# distances from one matrix product (the Gram form with |x|^2 and |y|^2 as extra columns), one
# pass each for the clamp, rsqrt and cut-offs, the pair weights p_ij with
#   p = 1/r^2 - r0/r^3 (below the cut-off; r0 = d0 or s0) for attackers and defenders, p = 1/r (HVU),
# and the force F_i = sum_j a_j p_ij (x_i - y_j) = x_i (P a)_i - (P (a y))_i from one more product,
# a_j = -alpha_I c_j, -alpha_d c_k, -K (the leader pull is the HVU column). The damage terms use
# the (N, M + 1) block [defenders, HVU] of the same matrix: both kernels (sigma_d and sigma_a) in
# one (chunk, 2, N, M + 1) array; the HVU column has shooter weight 0 in the defenders' kernel.
# Both matrix products take the small operand as a transposed (B, 4|5, K) array: MKL's batched
# GEMM is ~6x faster in that layout than with a contiguous (B, K, 4) one.
_SQRT_PI_2 = 2.0 / math.sqrt(math.pi)
_LOG2E = 1.0 / math.log(2.0)


def _others(p: Params, x, s, h, c_att, c_def):
    """Centred attackers xc (B, N, 3), the others y^T (B, 3, K) and their force weights a (B, K)."""
    centre = x.mean(1, keepdim=True)
    xc = x - centre
    yt = torch.cat([xc, s - centre, h[:, None, :] - centre], 1).transpose(1, 2)
    a = torch.cat([c_att * -p.alpha_i, c_def * -p.alpha_d, x.new_full((x.shape[0], 1), -p.k_leader)], 1)
    return xc, yt, a


def squared_distances(xc, yt, sq_x=None, out=None):
    """(B, N, K) |x_i - y_j|^2 in the Gram form, by one matrix product (sq_x: |x_i|^2, by default
    that of the first N points y; out: where to write it)."""
    sqy = (yt * yt).sum(1)  # (B, K)
    sq_x = sqy[:, : xc.shape[1]] if sq_x is None else sq_x
    one_n = xc.new_ones(xc.shape[0], xc.shape[1], 1)
    xa = torch.cat([xc, sq_x[..., None], one_n], -1)  # (B, N, 5)
    ya = torch.cat([yt * -2.0, sqy.new_ones(sqy.shape)[:, None], sqy[:, None]], 1)  # (B, 5, K)
    return torch.bmm(xa, ya) if out is None else torch.bmm(xa, ya, out=out)


def _inverse_distances(p: Params, r2, n: int, m: int, out=None):
    """1/r (r clamped at r_min), 0 beyond each block's cut-off and on the diagonal j = i (out: where
    to write it; ``r2`` itself for in place)."""
    inv = r2.clamp(min=p.r_min_sq) if out is None else torch.clamp(r2, min=p.r_min_sq, out=out)
    inv.diagonal(dim1=1, dim2=2).fill_(math.inf)  # j = i (the first N columns): excluded
    inv.rsqrt_()
    # the cut-off as a threshold on 1/r (r >= cutoff gives inv = 0 and so p = 0)
    torch.nn.functional.threshold_(inv[..., :n], p.d1_sq**-0.5, 0.0)
    torch.nn.functional.threshold_(inv[..., n : n + m], p.s0_sq**-0.5, 0.0)
    return inv


def _pair_weights_all(p: Params, inv, n: int, m: int, out=None):
    """p_ij: 1/r^2 - r0/r^3 for attackers (r0 = d0) and defenders (r0 = s0), 1/r for the HVU."""
    pw = inv * inv if out is None else torch.mul(inv, inv, out=out)
    pw[..., :n].addcmul_(pw[..., :n], inv[..., :n], value=-p.d0)
    pw[..., n : n + m].addcmul_(pw[..., n : n + m], inv[..., n : n + m], value=-p.s0)
    pw[..., n + m] = inv[..., n + m]
    return pw


def _damage_arrays(p: Params, r2, n: int, out=None):
    """z (B, 2, N, M + 1): the capped erfc arguments of both kernels (sigma_d, sigma_a) on [defenders, HVU]."""
    k = r2.new_tensor([p.kernel_d, p.kernel_a]).view(1, 2, 1, 1)
    z = torch.mul(r2[:, None, :, n:], k) if out is None else torch.mul(r2[:, None, :, n:], k, out=out)
    return z.clamp_(0.0, ERFC_CAP.get(r2.dtype, 8.0))


def _damage_weights(p: Params, e_att, e_def):
    """-lambda e dt of the shooters: the defenders' (B, 1, M + 1) (0 for the HVU column), the attackers' (B, N, 1)."""
    wd = torch.cat([e_def * -(p.lambda_d * p.dt), e_def.new_zeros(e_def.shape[0], 1)], 1)[:, None, :]
    return wd, (e_att * -(p.lambda_a * p.dt))[:, :, None]


def _log1p_(t, bound: float, work=None):
    """log1p(t) in place, for t in [-bound, 0]: in float32 with bound <= 0.01 by its series
    t (1 - t/2 + t^2/3 - t^3/4) (relative error below bound^4 / 5 = 2e-9, under float32 rounding;
    four fused multiply-adds instead of a transcendental), else ``log1p``. ``work``: a tensor of
    t's shape for the series' intermediate."""
    if t.dtype != torch.float32 or bound > 0.01:
        return t.log1p_()
    c = lambda v: t.new_tensor(v)  # noqa: E731
    q = torch.addcmul(c(1.0 / 3.0), t, c(-0.25)) if work is None else torch.addcmul(c(1.0 / 3.0), t, c(-0.25), out=work)
    torch.addcmul(c(-0.5), t, q, out=q)
    torch.addcmul(c(1.0), t, q, out=q)
    return t.mul_(q)


def forward(p: Params, x, s, h, c_att, c_def, e_att, e_def, save: bool = False):
    """(force, log_att, log_def, log_hvu) of one chunk, and (for the backward) what it keeps.

    The pair-sized temporaries live in scratch buffers (:func:`_scratch`); only what the backward
    keeps (1/r, z and Phi, with ``save``) is allocated afresh. Without ``save``, 1/r overwrites r^2
    and Phi overwrites z.
    """
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    xc, yt, a = _others(p, x, s, h, c_att, c_def)
    k = yt.shape[2]
    r2 = squared_distances(xc, yt, out=_scratch("r2", (b, n, k), x))
    z_shape = (b, 2, n, m + 1)
    z = _damage_arrays(p, r2, n, out=x.new_empty(z_shape) if save else _scratch("z", z_shape, x))
    inv = _inverse_distances(p, r2, n, m, out=x.new_empty(r2.shape) if save else r2)
    pw = _pair_weights_all(p, inv, n, m, out=_scratch("pw", inv.shape, x))
    vt = torch.cat([yt * a[:, None], a[:, None]], 1)  # (B, 4, K): [a y, a]
    agg = torch.bmm(pw, vt.transpose(1, 2))  # (B, N, 4)
    force = torch.addcmul(agg[..., :3].neg(), xc, agg[..., 3:])
    del pw

    wd, wa = _damage_weights(p, e_att, e_def)
    kern = torch.erfc(z) if save else z.erfc_()
    t = _scratch("t", z_shape, x)
    torch.mul(kern[:, 0], wd, out=t[:, 0])
    torch.mul(kern[:, 1], wa, out=t[:, 1])
    _log1p_(t, max(p.lambda_a, p.lambda_d) * p.dt, _scratch("q", z_shape, x))  # log(1 - lambda e dt Phi)
    log_att = t[:, 0].sum(-1)
    log_d = t[:, 1].sum(1)  # (B, M + 1)
    out = (force, log_att, log_d[:, :m], log_d[:, m])
    return out, ((xc, yt, a, agg, inv, z, kern, wd, wa) if save else None)


class PairKernel(torch.autograd.Function):
    """:func:`forward` with its backward written out.

    It keeps 1/r (B, N, K), the capped erfc arguments z and the kernel values (B, 2, N, M + 1), and
    recomputes the rest: the backward is four matrix products and about a dozen elementwise passes
    over the pair arrays, all of them into scratch buffers. The centring is not differentiated:
    every output depends on differences of positions only, so its contribution is zero (to rounding).
    """

    @staticmethod
    def forward(ctx, p: Params, x, s, h, c_att, c_def, e_att, e_def):
        with torch.no_grad():
            out, saved = forward(p, x, s, h, c_att, c_def, e_att, e_def, save=True)
        ctx.p, ctx.nm = p, (x.shape[1], s.shape[1])
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    def backward(ctx, g_force, g_log_att, g_log_def, g_log_hvu):
        p, (n, m) = ctx.p, ctx.nm
        xc, yt, a, agg, inv, z, kern, wd, wa = ctx.saved_tensors
        g_force = torch.zeros_like(xc) if g_force is None else g_force
        b = xc.shape[0]

        # forces: F_i = sum_j a_j p_ij (x_i - y_j)
        gfx = (g_force * xc).sum(-1, keepdim=True)  # (B, N, 1): gF_i . x_i
        u = torch.cat([g_force, gfx], -1)  # (B, N, 4)
        # -d_ij, with d_ij = a_j (gF_i . x_i - gF_i . y_j) = a_j gF_i . (x_i - y_j)
        nd = torch.bmm(u, torch.cat([yt * a[:, None], -a[:, None]], 1), out=_scratch("d", inv.shape, xc))
        # p_ij again (as _pair_weights_all, from v^2 kept for dp/dr^2)
        g2 = torch.mul(inv, inv, out=_scratch("g2", inv.shape, xc))  # v^2
        pw = _scratch("pw", inv.shape, xc)
        for sl, r0 in ((slice(0, n), p.d0), (slice(n, n + m), p.s0)):
            torch.addcmul(g2[..., sl], g2[..., sl], inv[..., sl], value=-r0, out=pw[..., sl])
        pw[..., n + m] = inv[..., n + m]
        q = torch.bmm(u.transpose(1, 2), pw)  # (B, 4, K): sum_i p_ij [gF_i, gF_i . x_i]
        # -dp/dr^2 = v^2 (v^2 - 1.5 r0 v^3) for p = v^2 - r0 v^3, v^2 (v / 2) for p = v (the HVU),
        # into pw's buffer; 0 where r was clamped at r_min (v = inv_max: rare, found by one max)
        gr = pw
        for sl, r0 in ((slice(0, n), p.d0), (slice(n, n + m), p.s0)):
            torch.addcmul(g2[..., sl], g2[..., sl], inv[..., sl], value=-1.5 * r0, out=gr[..., sl])
        torch.mul(inv[..., n + m], 0.5, out=gr[..., n + m])
        gr.mul_(g2).mul_(nd)  # dL/dr^2 of the force terms: (-dp/dr^2) (-d)
        del g2, nd
        inv_max = float(inv.new_full((16,), p.r_min_sq).rsqrt_()[0])  # the forward's (vectorised) rsqrt
        if bool(inv.max() >= inv_max):
            gr.masked_fill_(inv >= inv_max, 0.0)

        # damage: L = log1p(t), t = Phi(z) w, z = r^2 k (capped)
        g_ld = torch.cat([torch.zeros_like(wd[:, 0, :m]) if g_log_def is None else g_log_def,
                          (torch.zeros_like(wd[:, 0, 0]) if g_log_hvu is None else g_log_hvu)[:, None]], 1)
        g_la = torch.zeros_like(wa[..., 0]) if g_log_att is None else g_log_att
        rr = _scratch("t", kern.shape, xc)  # dL/dt = gL / (1 + t)
        torch.addcmul(kern.new_ones(()), kern[:, 0], wd, out=rr[:, 0])
        torch.addcmul(kern.new_ones(()), kern[:, 1], wa, out=rr[:, 1])
        rr.reciprocal_()
        rr[:, 0].mul_(g_la[:, :, None])
        rr[:, 1].mul_(g_ld[:, None, :])
        rk = torch.mul(rr, kern, out=_scratch("q", kern.shape, xc))
        g_wd = rk[:, 0].sum(1)  # (B, M + 1)
        g_wa = rk[:, 1].sum(-1)  # (B, N)
        del kern, rk
        # dPhi/dz = -2/sqrt(pi) exp(-z^2), 0 where z was capped; as 2^(-z^2 log2 e): exp2 is twice as
        # fast as exp here and stays fast at -inf, where torch's vectorised exp takes a slow path
        zero = z.new_zeros(())
        ez = torch.addcmul(zero, z, z, value=-_LOG2E, out=_scratch("q", z.shape, xc))
        cap = z.new_tensor(ERFC_CAP.get(z.dtype, 8.0))
        torch.nn.functional.threshold_(ez, float(torch.addcmul(zero, cap, cap, value=-_LOG2E)), -math.inf)  # z = cap
        ez.exp2_().mul_(rr)
        del rr
        ez[:, 0].mul_(wd * (-_SQRT_PI_2 * p.kernel_d))
        ez[:, 1].mul_(wa * (-_SQRT_PI_2 * p.kernel_a))
        gr[..., n:].add_(ez[:, 0].add_(ez[:, 1]))  # the sum over both kernels
        del ez

        # r2_ij = |x_i - y_j|^2: dL/dx_i = 2 sum_j G_ij (x_i - y_j), dL/dy_j = -2 sum_i G_ij (x_i - y_j)
        y1t = torch.cat([yt, yt.new_ones(b, 1, yt.shape[2])], 1)  # (B, 4, K)
        gy_r = torch.bmm(gr, y1t.transpose(1, 2))  # (B, N, 4): [sum_j G_ij y_j, sum_j G_ij]
        x1t = torch.cat([xc.transpose(1, 2), xc.new_ones(b, 1, n)], 1)  # (B, 4, N)
        gx_r = torch.bmm(x1t, gr)  # (B, 4, K): [sum_i G_ij x_i, sum_i G_ij]
        del gr
        g_x = 2.0 * (xc * gy_r[..., 3:] - gy_r[..., :3]) + g_force * agg[..., 3:]
        y = yt.transpose(1, 2)
        g_y = 2.0 * (y * gx_r[:, 3, :, None] - gx_r[:, :3].transpose(1, 2)) - q[:, :3].transpose(1, 2) * a[..., None]
        g_a = q[:, 3] - (y * q[:, :3].transpose(1, 2)).sum(-1)  # (B, K)
        g_x = g_x + g_y[:, :n]
        g_s, g_h = g_y[:, n : n + m], g_y[:, n + m]
        g_ca, g_cd = g_a[:, :n] * -p.alpha_i, g_a[:, n : n + m] * -p.alpha_d
        g_ea = g_wa * -(p.lambda_a * p.dt)
        g_ed = g_wd[:, :m] * -(p.lambda_d * p.dt)
        return None, g_x, g_s, g_h, g_ca, g_cd, g_ea, g_ed


def forward_traced(p: Params, x, s, h, c_att, c_def, e_att, e_def, differences: bool = False):
    """:func:`forward` written for ``torch.compile``: the same formulas, out of place, the
    masks as ``torch.where``; differentiable by autograd (AOTAutograd derives the backward).

    ``differences=True`` forms the difference vectors x_i - y_j (a (B, N, K, 3) array) instead of the
    Gram form, in the original coordinates: exact however far apart the points are (the Gram form
    cancels catastrophically when one point is far from the others: :func:`needs_differences`).
    """
    n, m = x.shape[1], s.shape[1]
    xc, yt, a = _others(p, x, s, h, c_att, c_def)
    if differences:
        y = torch.cat([x, s, h[:, None, :]], 1)  # (B, K, 3), not centred
        d = x[:, :, None, :] - y[:, None, :, :]  # (B, N, K, 3)
        r2 = (d * d).sum(-1)
    else:
        r2 = squared_distances(xc, yt)
    k = r2.shape[2]
    col = torch.arange(k, device=x.device)
    # per column: the cut-off on 1/r (the HVU has none) and r0 (the HVU's p = 1/r has none)
    cut = torch.where(col < n, p.d1_sq**-0.5, torch.where(col < n + m, p.s0_sq**-0.5, 0.0)).to(x.dtype)
    r0 = torch.where(col < n, p.d0, p.s0).to(x.dtype)
    diag = col[None, :] == torch.arange(n, device=x.device)[:, None]  # (N, K): j = i
    v = torch.rsqrt(r2.clamp(min=p.r_min_sq))
    v = torch.where(diag | (v <= cut), 0.0, v)
    v2 = v * v
    pw = torch.where(col == n + m, v, v2 - r0 * v2 * v)
    if differences:
        force = torch.einsum("bnk,bnkc->bnc", pw * a[:, None, :], d)
    else:
        agg = torch.bmm(pw, torch.cat([yt * a[:, None], a[:, None]], 1).transpose(1, 2))  # (B, N, 4)
        force = xc * agg[..., 3:] - agg[..., :3]

    cap = ERFC_CAP.get(r2.dtype, 8.0)
    wd, wa = _damage_weights(p, e_att, e_def)
    rd = r2[..., n:]
    t_att = torch.erfc((rd * p.kernel_d).clamp(0.0, cap)) * wd  # (B, N, M + 1)
    t_def = torch.erfc((rd * p.kernel_a).clamp(0.0, cap)) * wa
    bound = max(p.lambda_a, p.lambda_d) * p.dt
    if t_att.dtype == torch.float32 and bound <= 0.01:
        log1p = lambda t: t * (1.0 + t * (-0.5 + t * (1.0 / 3.0 - 0.25 * t)))  # noqa: E731
    else:
        log1p = torch.log1p
    log_att = log1p(t_att).sum(-1)
    log_d = log1p(t_def).sum(1)
    return force, log_att, log_d[:, :m], log_d[:, m]

