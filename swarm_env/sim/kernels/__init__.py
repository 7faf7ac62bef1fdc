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
* the **fused native step** (:mod:`.native_step`): not an evaluation but the whole physics step
  (mode rules, integrator, P0 removals, log-space hazards) for n steps per C call, forward and
  backward, around the native kernel's pair code; the simulator takes it where it applies;
* the **compiled** variant (:mod:`.compiled`): the torch kernel through ``torch.compile``
  (``compile=True``, the scenario field ``compile_kernel``).

The exact log-space hazards of the gradient-based optimisers (:mod:`.hazards`) are re-exported
here too. No back-end imports another's private names: what they share is in :mod:`.shared` and
:mod:`swarm_env.sim.model`, and the dispatch below is the only place that knows them all.
"""

from __future__ import annotations

import math

import torch

from ..model import Params
from . import compiled, native, native_step, torch_pairs
from .hazards import log1mexp_of_log, log_hazards, log_pair_hazard
from .neighbors import NeighborLists, evaluate_neighbors
from .shared import Evaluation, in_chunks

__all__ = [
    "INTERACTIONS",
    "NEIGHBOR_MIN_AGENTS",
    "NEIGHBOR_MIN_AGENTS_NATIVE",
    "NEIGHBOR_PAIR_COST",
    "Evaluation",
    "NeighborLists",
    "auto_path",
    "compiled_all_pairs",
    "evaluate",
    "evaluate_all_pairs",
    "evaluate_block",
    "log1mexp_of_log",
    "log_hazards",
    "log_pair_hazard",
    "native_kernel_active",
    "neighbor_fraction",
    "release_scratch",
    "resolve_interaction",
    "use_native_kernel",
    "use_native_step",
]

use_native_step = native_step.use_native_step

release_scratch = torch_pairs.release_scratch

INTERACTIONS = ("auto", "all_pairs", "neighbor")
# "auto" never considers the neighbour path below this many agents (N + M): there every pair is
# cheap, and the lists cost more than they save. Above it, it estimates both paths' work on the
# configuration at hand (:func:`auto_path`).
NEIGHBOR_MIN_AGENTS = 600
NEIGHBOR_MIN_AGENTS_NATIVE = 2000
NEIGHBOR_CHUNK_AGENTS = 25_000
# cost of one candidate pair of the neighbour lists relative to one pair of the all-pairs kernel, as
# measured with benchmarks/bench_scale.py (CPU, float32, B = 1, constant density): the native kernel
# breaks even with the neighbour path at N + M ~ 8,000, where each attacker has ~150 candidates in
# its lists (about 1/50 of its N + M pairs); the torch kernel at N + M ~ 600 (about 1/12)
NEIGHBOR_PAIR_COST = {"native": 50.0, "torch": 12.0}


def resolve_interaction(interaction: str, n_agents: int, like: torch.Tensor | None = None) -> str:
    """The path ("all_pairs", "neighbor" or, for a large swarm under "auto", "auto": decided per
    configuration by :func:`auto_path`) that ``interaction`` selects for N + M agents; ``like`` (a
    tensor of the simulation's dtype and device) says which all-pairs kernel would run."""
    if interaction not in INTERACTIONS:
        raise ValueError(f"interaction must be one of {INTERACTIONS}, got {interaction!r}")
    if interaction == "auto":
        native_ok = like is not None and _native_ok(like)
        return "auto" if n_agents >= (NEIGHBOR_MIN_AGENTS_NATIVE if native_ok else NEIGHBOR_MIN_AGENTS) else "all_pairs"
    return interaction


def neighbor_fraction(p: Params, x: torch.Tensor, s: torch.Tensor, kernel_tolerance: float, skin: float) -> float:
    """The expected share of the N (N + M) pairs of a configuration that the neighbour lists hold.

    From each engagement's density: its attackers' bounding box (each side at least the cut-off),
    with the agents taken as spread uniformly inside, holds a share min(1, v / V) of every attacker's
    partners within a cut-off ball of volume v (r + skin; the cohesion range for attackers, the
    repulsion and damage range for defenders). A dense swarm (the default layout with thousands of
    attackers) gives a share near 1, where the lists are as large as the pair matrix and far slower.
    """
    from .neighbors import interaction_cutoffs

    r_aa, r_ad = interaction_cutoffs(p, kernel_tolerance)
    with torch.no_grad():
        lo, hi = x.amin(1), x.amax(1)  # (B, 3)
        ext = (hi - lo).double()
        b, n, m = x.shape[0], x.shape[1], s.shape[1]
        out = 0.0
        for r, partners in ((r_aa + skin, n), (r_ad + skin, m)):
            if partners == 0:
                continue
            vol = ext.clamp(min=2.0 * r).prod(-1)  # (B,)
            share = (4.0 / 3.0 * math.pi * r**3 / vol).clamp(max=1.0)
            out += float((share * partners).sum()) * n
        return out / max(1, b * n * (n + m))


def auto_path(p: Params, x: torch.Tensor, s: torch.Tensor, kernel_tolerance: float, skin: float) -> str:
    """"auto"'s choice for one configuration: the neighbour path when its estimated work (the lists'
    size, :func:`neighbor_fraction`, times the cost of a listed pair, :data:`NEIGHBOR_PAIR_COST`) is
    below the all-pairs kernel's, else all pairs."""
    cost = NEIGHBOR_PAIR_COST["native" if _native_ok(x) else "torch"]
    return "neighbor" if neighbor_fraction(p, x, s, kernel_tolerance, skin) * cost < 1.0 else "all_pairs"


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
    skin: float = 1.0,
) -> Evaluation:
    """Forces and attrition log-factors of one configuration, by the chosen interaction path.

    Args:
        p, x, s, h, c_att, c_def, e_att, e_def: as :func:`evaluate_all_pairs`.
        interaction: "all_pairs" (the reference: every pair, O((N + M)^2) per engagement),
            "neighbor" (cell lists, :func:`swarm_env.sim.kernels.neighbors.evaluate_neighbors`: O(N + M)
            at constant density) or "auto" (all pairs below :data:`NEIGHBOR_MIN_AGENTS` agents, above
            it the path of less estimated work on this configuration: :func:`auto_path`).
        kernel_tolerance: damage-kernel cut-off of the neighbour path
            (:func:`swarm_env.sim.model.damage_cutoff_sq`).
        compile: run the all-pairs kernel through ``torch.compile`` (:func:`compiled_all_pairs`;
            eager with a warning if that fails).
        neighbor_cache: a :class:`NeighborLists` (Verlet lists reused across calls) for the
            neighbour path; None builds fresh lists.
        skin: the Verlet skin of the lists (for "auto"'s estimate of their size).
    """
    path = resolve_interaction(interaction, x.shape[1] + s.shape[1], x)
    if path == "auto":
        path = auto_path(p, x, s, kernel_tolerance, skin)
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
