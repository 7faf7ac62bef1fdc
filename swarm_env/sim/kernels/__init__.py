"""The pair evaluation of one configuration, behind one interface (the back-ends live beside it).

Every physics step evaluates one configuration (positions, force weights c and shooter weights e
at one time) into an :class:`Evaluation`: the attackers' position-dependent force and the log of
every survival factor of the step. :func:`evaluate` is the one entry point the physics
(:mod:`swarm_env.sim.physics`) calls; it chooses a back-end:

* the **native kernel** (:mod:`.native`): the fused C all-pairs kernel, forward and backward, on
  CPU in float32 and float64 wherever it could be built (the default there);
* the **torch kernel** (:mod:`.torch_pairs`): the same formulas in torch (eager with a hand-written
  backward; a traced functional copy for ``torch.compile``): every other device and dtype, the
  fallback without a C compiler, and the reference the tests compare the others with;
* the **neighbour-list kernel** (:mod:`.neighbors`): cell and Verlet lists, O(N + M) at constant
  density, for thousands of agents (``interaction="neighbor"``, or ``"auto"`` by size);
* the **compiled** variant (:mod:`.compiled`): the torch kernel through ``torch.compile``
  (``compile=True``, the scenario field ``compile_kernel``).

The exact log-space hazards of the gradient-based optimisers (:mod:`.hazards`) are re-exported
here too. No back-end imports another's private names: what they share is in :mod:`.shared` and
:mod:`swarm_env.sim.model`, and the dispatch below is the only place that knows them all.
"""

from __future__ import annotations

import torch

from ..model import Params
from . import compiled, native, torch_pairs
from .hazards import log1mexp_of_log, log_hazards, log_pair_hazard
from .neighbors import NeighborLists, evaluate_neighbors
from .shared import Evaluation, in_chunks

__all__ = [
    "INTERACTIONS",
    "NEIGHBOR_MIN_AGENTS",
    "NEIGHBOR_MIN_AGENTS_NATIVE",
    "Evaluation",
    "NeighborLists",
    "compiled_all_pairs",
    "evaluate",
    "evaluate_all_pairs",
    "evaluate_block",
    "log1mexp_of_log",
    "log_hazards",
    "log_pair_hazard",
    "native_kernel_active",
    "release_scratch",
    "resolve_interaction",
    "use_native_kernel",
]

release_scratch = torch_pairs.release_scratch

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
        native_ok = like is not None and _native_ok(like)
        return "neighbor" if n_agents >= (NEIGHBOR_MIN_AGENTS_NATIVE if native_ok else NEIGHBOR_MIN_AGENTS) else "all_pairs"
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
            "neighbor" (cell lists, :func:`swarm_env.sim.kernels.neighbors.evaluate_neighbors`: O(N + M)
            at constant density) or "auto" (by N + M, see :data:`NEIGHBOR_MIN_AGENTS`).
        kernel_tolerance: damage-kernel cut-off of the neighbour path
            (:func:`swarm_env.sim.model.damage_cutoff_sq`).
        compile: run the all-pairs kernel through ``torch.compile`` (:func:`compiled_all_pairs`;
            eager with a warning if that fails).
        neighbor_cache: a :class:`NeighborLists` (Verlet lists reused across calls) for the
            neighbour path; None builds fresh lists.
    """
    path = resolve_interaction(interaction, x.shape[1] + s.shape[1], x)
    if path == "neighbor":
        # engagements in chunks of about NEIGHBOR_CHUNK_AGENTS agents: the pair arrays of one chunk
        # stay cache-sized, which keeps the cost per agent flat as B grows; one Verlet cache each
        def one(k: int, *args: torch.Tensor) -> Evaluation:
            cache = neighbor_cache if neighbor_cache is None or k < 0 else neighbor_cache.sub(k)
            return evaluate_neighbors(p, *args, kernel_tolerance=kernel_tolerance, cache=cache)

        step = max(1, NEIGHBOR_CHUNK_AGENTS // max(1, x.shape[1] + s.shape[1]))
        return in_chunks(one, step, x, s, h, c_att, c_def, e_att, e_def)
    if compile:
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

    Engagements are evaluated in chunks (see :func:`swarm_env.sim.kernels.torch_pairs.chunk_size`);
    ``_kernel_fn`` replaces the per-chunk kernel (:func:`compiled_all_pairs` passes its compiled
    version of it).

    Args:
        p: physics constants.
        x: (B, N, 3) attacker positions; s: (B, M, 3) defender positions; h: (B, 3) HVU.
        c_att, c_def: (B, N), (B, M) force weights c of the interacting agents (mode rule).
        e_att, e_def: (B, N), (B, M) shooter weights e (mode rule).
    """
    # the native kernel streams engagement by engagement: no chunks (and one thread start per call)
    step = x.shape[0] if _kernel_fn is None and _native_ok(x) else torch_pairs.chunk_size(x.shape[1], s.shape[1])
    fn = evaluate_block if _kernel_fn is None else _kernel_fn
    return in_chunks(lambda k, *args: fn(p, *args), step, x, s, h, c_att, c_def, e_att, e_def)


def compiled_all_pairs(
    p: Params,
    x: torch.Tensor,
    s: torch.Tensor,
    h: torch.Tensor,
    c_att: torch.Tensor,
    c_def: torch.Tensor,
    e_att: torch.Tensor,
    e_def: torch.Tensor,
) -> Evaluation:
    """:func:`evaluate_all_pairs` with the per-chunk kernel compiled (:mod:`.compiled`).

    Same arguments and result; falls back to the eager kernel (with one warning) when
    ``torch.compile`` is missing, disabled (environment variable ``SWARM_NO_COMPILE``) or fails.
    """
    if not compiled.usable():
        return evaluate_all_pairs(p, x, s, h, c_att, c_def, e_att, e_def)

    def chunk(p: Params, *args: torch.Tensor) -> Evaluation:
        out = compiled.evaluate(p, *args)
        return out if out is not None else evaluate_block(p, *args)

    return evaluate_all_pairs(p, x, s, h, c_att, c_def, e_att, e_def, _kernel_fn=chunk)


# The fused C kernel (:mod:`.native`) replaces the torch kernel on CPU in float32 and float64
# whenever it could be built; :func:`use_native_kernel` switches it off (the tests compare the two),
# as does SWARM_NO_NATIVE=1 before the first evaluation.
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
    return native.available()


def evaluate_block(p: Params, x, s, h, c_att, c_def, e_att, e_def) -> Evaluation:
    """The all-pairs kernel on one block of engagements (no chunking): the native kernel where it is
    in use, else the torch kernel (:func:`swarm_env.sim.kernels.torch_pairs.evaluate`); inside a
    compiled caller (the environments' compiled decision) the torch kernel's traced copy."""
    args = (x, s, h, c_att, c_def, e_att, e_def)
    if torch.compiler.is_compiling():
        return torch_pairs.evaluate_traced(p, *args)
    if _native_ok(x) and all(t.dtype == x.dtype and t.device == x.device for t in args):
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in args)
        return Evaluation(*(native.PairKernel.apply(p, *args) if grad else native.forward(p, *args)))
    return torch_pairs.evaluate(p, *args)
