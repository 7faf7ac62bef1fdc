"""Pure batched physics of MODEL.md: forces, damage kernel, attrition factors, saturation.

All functions take batched tensors (leading dimension B, engagements) and return new tensors;
nothing is modified in place, so every function is differentiable with torch autograd. The
:class:`~swarm_env.simulator.Simulator` composes them; nothing else in the project integrates
physics.

Pair sums use the Gram form ``|x_i - x_j|^2 = |x_i|^2 + |x_j|^2 - 2 x_i . x_j`` and
``sum_j w_ij (x_i - x_j) = x_i sum_j w_ij - (W x)_i`` so that only scalar (B, N, N) pair
matrices are formed (never (B, N, N, 3) difference vectors), in engagement chunks sized to stay
in cache. Coordinates are centred on each engagement's swarm centroid first (the forces are
translation invariant), which keeps the float32 rounding of the Gram form near 1e-5 in r^2 for
swarms of radius ~10; use float64 where more is needed.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import torch

from .scenario import Scenario

__all__ = [
    "INTERACTIONS",
    "LOG_ZERO",
    "NEIGHBOR_MIN_AGENTS",
    "NEIGHBOR_MIN_AGENTS_NATIVE",
    "Evaluation",
    "Params",
    "damage_cutoff_sq",
    "damage_kernel",
    "evaluate",
    "evaluate_all_pairs",
    "g_cohesion",
    "g_repulsion",
    "log1mexp_of_log",
    "log_hazards",
    "log_pair_hazard",
    "native_kernel_active",
    "release_scratch",
    "resolve_interaction",
    "saturate",
    "use_native_kernel",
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
    lambda * tolerance; the neighbour path (:mod:`swarm_env.neighbors`) neglects exactly those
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


# -- the one pairwise evaluation per step -----------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    """Everything one configuration (positions, weights, alive flags at one time) determines.

    Attributes:
        force: (B, N, 3) position-dependent attacker acceleration F (cohesion + defender
            repulsion + leader pull), before damping and saturation.
        log_att: (B, N) sum_k log(1 - d_att_ik e_k dt): log of each attacker's survival factor.
        log_def: (B, M) sum_i log(1 - d_def_ki e_i dt).
        log_hvu: (B,) sum_i log(1 - d_hvu_i e_i dt).
    """

    force: torch.Tensor
    log_att: torch.Tensor
    log_def: torch.Tensor
    log_hvu: torch.Tensor


# Elements of one (chunk, N, N + M) pair block per torch thread. Measured (paper_100v25, P2, float32,
# B = 1024, benchmarks/bench_sim.py's state, 2-core AMD EPYC with 512 KB L2 per core and a shared
# 32 MB L3): 1 thread is fastest at 0.8-1.0M elements per chunk (64-83 engagements; 32 and 256 are
# 10-15 % slower, 4-16 up to 4x slower: the ~100 operator calls per chunk then dominate); 2 threads
# at 1.6-6M (128-512 engagements), 15 % faster than at 1M. The block is far larger than L2, so this
# is a measured optimum between per-call overhead and L3 traffic, not a cache size.
CHUNK_ELEMENTS_PER_THREAD = 1 << 20


def _chunk_size(n: int, m: int) -> int:
    """Engagements per chunk of the all-pairs kernel (see :data:`CHUNK_ELEMENTS_PER_THREAD`)."""
    return max(1, CHUNK_ELEMENTS_PER_THREAD * max(1, torch.get_num_threads()) // max(1, n * (n + m)))


INTERACTIONS = ("auto", "all_pairs", "neighbor")
# "auto" uses the neighbour path from this many agents (N + M) on; measured with
# benchmarks/bench_scale.py on CPU, float32, B = 1, constant density: with the torch kernel the two
# paths break even at a few hundred agents; the native kernel (no pair arrays) is faster than the
# neighbour path up to N = 3,200 + M = 800 (2x) and even at N = 6,400 + M = 1,600 (1.0x).
NEIGHBOR_MIN_AGENTS = 600
NEIGHBOR_MIN_AGENTS_NATIVE = 8000
NEIGHBOR_CHUNK_AGENTS = 25_000


def resolve_interaction(interaction: str, n_agents: int, like: torch.Tensor | None = None) -> str:
    """The path ("all_pairs" or "neighbor") that ``interaction`` selects for N + M agents; ``like``
    (a tensor of the simulation's dtype and device) lets "auto" take the native kernel's break-even."""
    if interaction not in INTERACTIONS:
        raise ValueError(f"interaction must be one of {INTERACTIONS}, got {interaction!r}")
    if interaction == "auto":
        native = like is not None and _native_ok(like)
        return "neighbor" if n_agents >= (NEIGHBOR_MIN_AGENTS_NATIVE if native else NEIGHBOR_MIN_AGENTS) else "all_pairs"
    return interaction


def evaluate(
    p: Params,
    x: torch.Tensor,
    s: torch.Tensor,
    h: torch.Tensor,
    c_att: torch.Tensor,
    c_def: torch.Tensor,
    e_att: torch.Tensor,
    e_def: torch.Tensor,
    *,
    interaction: str = "all_pairs",
    kernel_tolerance: float = 1e-6,
    compile: bool = False,
    neighbor_cache=None,
) -> Evaluation:
    """Forces and attrition log-factors of one configuration, by the chosen interaction path.

    Args:
        p, x, s, h, c_att, c_def, e_att, e_def: as :func:`evaluate_all_pairs`.
        interaction: "all_pairs" (the reference: every pair, O((N + M)^2) per engagement),
            "neighbor" (cell lists, :func:`swarm_env.neighbors.evaluate_neighbors`: O(N + M) at
            constant density) or "auto" (by N + M, see :data:`NEIGHBOR_MIN_AGENTS`).
        kernel_tolerance: damage-kernel cut-off of the neighbour path (:func:`damage_cutoff_sq`).
        compile: run the all-pairs kernel through ``torch.compile``
            (:func:`swarm_env.compiled.compiled_all_pairs`; eager with a warning if that fails).
        neighbor_cache: a :class:`swarm_env.neighbors.NeighborLists` (Verlet lists reused
            across calls) for the neighbour path; None builds fresh lists.
    """
    path = resolve_interaction(interaction, x.shape[1] + s.shape[1], x)
    if path == "neighbor":
        from .neighbors import evaluate_neighbors

        # engagements in chunks of about NEIGHBOR_CHUNK_AGENTS agents: the pair arrays of one chunk
        # stay cache-sized, which keeps the cost per agent flat as B grows; one Verlet cache each
        def one(k: int, *args: torch.Tensor) -> Evaluation:
            cache = neighbor_cache if neighbor_cache is None or k < 0 else neighbor_cache.sub(k)
            return evaluate_neighbors(p, *args, kernel_tolerance=kernel_tolerance, cache=cache)

        step = max(1, NEIGHBOR_CHUNK_AGENTS // max(1, x.shape[1] + s.shape[1]))
        return _in_chunks(one, step, x, s, h, c_att, c_def, e_att, e_def)
    if compile:
        from .compiled import compiled_all_pairs

        return compiled_all_pairs(p, x, s, h, c_att, c_def, e_att, e_def)
    return evaluate_all_pairs(p, x, s, h, c_att, c_def, e_att, e_def)


def evaluate_all_pairs(
    p: Params,
    x: torch.Tensor,
    s: torch.Tensor,
    h: torch.Tensor,
    c_att: torch.Tensor,
    c_def: torch.Tensor,
    e_att: torch.Tensor,
    e_def: torch.Tensor,
    _kernel_fn=None,
) -> Evaluation:
    """Forces and attrition log-factors of one configuration, from every pair (the reference).

    Engagements are evaluated in chunks (see :func:`_chunk_size`); ``_kernel_fn`` replaces the
    per-chunk kernel (:mod:`swarm_env.compiled` passes its compiled version of it).

    Args:
        p: physics constants.
        x: (B, N, 3) attacker positions; s: (B, M, 3) defender positions; h: (B, 3) HVU.
        c_att, c_def: (B, N), (B, M) force weights c of the interacting agents (mode rule).
        e_att, e_def: (B, N), (B, M) shooter weights e (mode rule).
    """
    # the native kernel streams engagement by engagement: no chunks (and one thread start per call)
    step = x.shape[0] if _kernel_fn is None and _native_ok(x) else _chunk_size(x.shape[1], s.shape[1])
    fn = _evaluate if _kernel_fn is None else _kernel_fn
    return _in_chunks(lambda k, *args: fn(p, *args), step, x, s, h, c_att, c_def, e_att, e_def)


def _in_chunks(fn, step: int, *batched: torch.Tensor) -> Evaluation:
    """``fn(k, *chunk)`` on engagement chunks of ``step`` (k = chunk index; -1: the whole batch), concatenated."""
    b = batched[0].shape[0]
    if b <= step:
        return fn(-1, *batched)
    parts = [fn(k, *(t[i : i + step] for t in batched)) for k, i in enumerate(range(0, b, step))]
    return Evaluation(*(torch.cat(t) for t in zip(*((e.force, e.log_att, e.log_def, e.log_hvu) for e in parts))))


# Phi(x) = erfc(x / sqrt 2) below the smallest normal float is a denormal, and denormal
# arithmetic is ~20x slower on CPUs. The kernel argument erfc(z) is therefore capped at z_cap,
# where erfc(z_cap) is already negligible: erfc(8) = 1.1e-29 (float32), erfc(25) = 8.3e-274
# (float64). The error this adds to any rate is at most lambda * erfc(z_cap).
_ERFC_CAP = {torch.float32: 8.0, torch.float64: 25.0}


def _kernel(z: torch.Tensor) -> torch.Tensor:
    return torch.erfc(z.clamp(max=_ERFC_CAP.get(z.dtype, 8.0)))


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


def _pair_weights(r2: torch.Tensor, r_min_sq: float, cutoff_sq: float, r_zero: float) -> torch.Tensor:
    """(r_zero / r^2 - 1 / r) / r for r^2 < cutoff_sq, else 0: g(r) / r without its alpha."""
    return _neg_pair_weights(r2, r_min_sq, cutoff_sq, r_zero).neg_()


# The fused C kernel (:mod:`swarm_env.native`) replaces the torch kernel below on CPU in float32 and
# float64 whenever it could be built; :func:`use_native_kernel` switches it off (the tests compare
# the two), as does SWARM_NO_NATIVE=1 before the first evaluation.
_NATIVE = {"enabled": True}


def use_native_kernel(enabled: bool) -> bool:
    """Use the native kernel where it is available (True, the default) or always the torch kernel;
    returns the previous setting."""
    old, _NATIVE["enabled"] = _NATIVE["enabled"], bool(enabled)
    return old


def native_kernel_active(x: torch.Tensor | None = None) -> bool:
    """Whether evaluations (of tensors like ``x``: CPU, float32 or float64) run the native kernel."""
    return _native_ok(x if x is not None else torch.empty(0))


def _native_ok(x: torch.Tensor) -> bool:
    if not _NATIVE["enabled"] or x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64):
        return False
    from . import native

    return native.available()


def _evaluate(p: Params, x, s, h, c_att, c_def, e_att, e_def) -> Evaluation:
    """The all-pairs kernel on one chunk: the native kernel (:mod:`swarm_env.native`) where it is in
    use, else :func:`_pair_forward`, through :class:`_PairKernel` when a gradient is needed (its
    hand-written backward saves three pair arrays instead of autograd's dozens)."""
    args = (x, s, h, c_att, c_def, e_att, e_def)
    if torch.compiler.is_compiling():  # inside a compiled caller (the env's decision): the functional copy,
        return _evaluate_traced(p, *args)  # since ``out=`` into strided views breaks (B > 1: fails) the graph
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in args)
    if _native_ok(x) and all(t.dtype == x.dtype and t.device == x.device for t in args):
        from . import native

        return Evaluation(*(native.PairKernel.apply(p, *args) if grad else native.forward(p, *args)))
    if grad:
        return Evaluation(*_PairKernel.apply(p, *args))
    with torch.no_grad():
        return Evaluation(*_pair_forward(p, *args)[0])


def _evaluate_traced(p: Params, x, s, h, c_att, c_def, e_att, e_def) -> Evaluation:
    """The all-pairs kernel on one chunk for ``torch.compile`` (:mod:`swarm_env.compiled`):
    :func:`_pair_forward_traced`, which Dynamo traces into one graph (the eager kernel's ``out=``
    arguments into strided views are graph breaks) and autograd differentiates."""
    return Evaluation(*_pair_forward_traced(p, x, s, h, c_att, c_def, e_att, e_def))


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


def _squared_distances(xc, yt, sq_x=None, out=None):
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
    return z.clamp_(0.0, _ERFC_CAP.get(r2.dtype, 8.0))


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


def _pair_forward(p: Params, x, s, h, c_att, c_def, e_att, e_def, save: bool = False):
    """(force, log_att, log_def, log_hvu) of one chunk, and (for the backward) what it keeps.

    The pair-sized temporaries live in scratch buffers (:func:`_scratch`); only what the backward
    keeps (1/r, z and Phi, with ``save``) is allocated afresh. Without ``save``, 1/r overwrites r^2
    and Phi overwrites z.
    """
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    xc, yt, a = _others(p, x, s, h, c_att, c_def)
    k = yt.shape[2]
    r2 = _squared_distances(xc, yt, out=_scratch("r2", (b, n, k), x))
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


class _PairKernel(torch.autograd.Function):
    """:func:`_pair_forward` with its backward written out.

    It keeps 1/r (B, N, K), the capped erfc arguments z and the kernel values (B, 2, N, M + 1), and
    recomputes the rest: the backward is four matrix products and about a dozen elementwise passes
    over the pair arrays, all of them into scratch buffers. The centring is not differentiated:
    every output depends on differences of positions only, so its contribution is zero (to rounding).
    """

    @staticmethod
    def forward(ctx, p: Params, x, s, h, c_att, c_def, e_att, e_def):
        with torch.no_grad():
            out, saved = _pair_forward(p, x, s, h, c_att, c_def, e_att, e_def, save=True)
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
        cap = z.new_tensor(_ERFC_CAP.get(z.dtype, 8.0))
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


def _pair_forward_traced(p: Params, x, s, h, c_att, c_def, e_att, e_def):
    """:func:`_pair_forward` written for ``torch.compile``: the same formulas, out of place, the
    masks as ``torch.where``; differentiable by autograd (AOTAutograd derives the backward)."""
    n, m = x.shape[1], s.shape[1]
    xc, yt, a = _others(p, x, s, h, c_att, c_def)
    r2 = _squared_distances(xc, yt)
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
    agg = torch.bmm(pw, torch.cat([yt * a[:, None], a[:, None]], 1).transpose(1, 2))  # (B, N, 4)
    force = xc * agg[..., 3:] - agg[..., :3]

    cap = _ERFC_CAP.get(r2.dtype, 8.0)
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


# -- exact hazards in log space (the gradient-based optimisers' objective) ---------------------
# The kernel above is capped for speed: beyond the cap every pair contributes the same floor and
# its gradient is exactly zero. Where the objective must keep a gradient however far the pairs
# are (the HVU already "safe in the model", defenders far from the swarm), the hazards are
# computed in log space instead: log Phi(x) = log 2 + log_ndtr(-x) is finite and smooth far into
# the tail (log_ndtr(-x) ~ -x^2 / 2), so no term underflows and none is floored.
LOG_ZERO = -1e30
"""Stand-in for log 0 (no hazard): finite, so that logsumexp and its gradient stay NaN-free."""

_LOG2 = math.log(2.0)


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
    centre = x.mean(1, keepdim=True)  # Gram form on centred coordinates, as in the forward kernel
    xc, sc = x - centre, s - centre
    r2 = _squared_distances(xc, sc.transpose(1, 2), (xc * xc).sum(-1)).clamp_(min=0.0)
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
