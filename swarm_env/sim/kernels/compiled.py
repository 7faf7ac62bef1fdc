"""The all-pairs torch kernel through ``torch.compile``, with an eager fallback.

The all-pairs evaluation is a short chain of elementwise passes over (chunk, N, N + M) pair
matrices around two batched matrix products; inductor fuses the passes into a few loops
(C++/OpenMP on CPU, Triton on GPU), which saves memory traffic. The per-chunk kernel
(:func:`swarm_env.sim.kernels.torch_pairs.evaluate_traced`: the eager kernel's formulas without
``out=`` writes into views, so Dynamo traces it as one graph) is compiled once per process
(``dynamic=False``: one specialisation per chunk shape and dtype, cached by torch) and used by
:func:`swarm_env.sim.kernels.compiled_all_pairs`; when a gradient is needed on CPU the eager
kernel with its hand-written backward runs instead (it is faster there).

Compilation needs a C++ compiler on CPU (gcc) and takes tens of seconds the first time; when it
is unavailable or fails, :func:`evaluate` returns None after one warning and the caller runs the
eager kernel, so results never depend on whether compilation worked (they agree to float
rounding). Enable it with the scenario field ``compile_kernel: true``;
``benchmarks/bench_scale.py`` reports eager against compiled and the compile time. Where torch's
compile caches live is :mod:`swarm_env.sim.compilation`'s business.
"""

from __future__ import annotations

import os
import time
import warnings

import torch

from ..compilation import cache_scope
from ..model import Params
from . import torch_pairs
from .shared import Evaluation

__all__ = ["compile_available", "compile_seconds", "evaluate", "reset_compiled", "usable"]

_state: dict = {"fn": None, "failed": None, "seconds": 0.0, "seen": set()}


def compile_available() -> bool:
    """Whether ``torch.compile`` can be tried here (it may still fail on first use)."""
    if os.environ.get("SWARM_NO_COMPILE"):
        return False
    return hasattr(torch, "compile") and _state["failed"] is None


def compile_seconds() -> float:
    """Wall time of the first call per input signature (compilation included), this process."""
    return _state["seconds"]


def reset_compiled() -> None:
    """Forget the compiled kernel and any failure (the next call compiles again)."""
    _state.update(fn=None, failed=None, seconds=0.0, seen=set())
    if hasattr(torch, "_dynamo"):
        torch._dynamo.reset()


def usable() -> bool:
    """Whether compilation may be tried (``torch.compile`` exists, ``SWARM_NO_COMPILE`` is unset); warns once when not."""
    if hasattr(torch, "compile") and not os.environ.get("SWARM_NO_COMPILE"):
        return True
    if _state["failed"] is None:
        _fallback("torch.compile missing" if not hasattr(torch, "compile") else "SWARM_NO_COMPILE is set")
    return False


def _kernel():
    if _state["fn"] is None:
        _state["fn"] = torch.compile(torch_pairs.evaluate_traced, dynamic=False, fullgraph=False)
    return _state["fn"]


def _fallback(reason: str) -> None:
    _state["failed"] = reason
    warnings.warn(f"torch.compile of the all-pairs kernel is unavailable ({reason}); running it eagerly",
                  RuntimeWarning, stacklevel=3)


def evaluate(p: Params, *args: torch.Tensor) -> Evaluation | None:
    """The compiled per-chunk kernel on ``args`` (as the eager kernel's), or None where the eager
    kernel must run: compilation failed (warned once), or a gradient on CPU."""
    grad = torch.is_grad_enabled() and any(a.requires_grad for a in args)
    if _state["failed"] is not None or (grad and args[0].device.type == "cpu"):
        # a gradient on CPU: the eager kernel and its hand-written backward, 2.7x faster than
        # inductor's fused forward with AOTAutograd's backward on the 2-core machine we measured
        # (inductor's vectorised erfc is 2.3x slower than eager's; docs/performance.md)
        return None
    fn = _kernel()
    sig = (p, *((a.shape, a.dtype, a.device, a.requires_grad) for a in args))
    first = sig not in _state["seen"]
    t0 = time.perf_counter()
    try:
        if first:
            with cache_scope():
                out = fn(p, *args)
        else:
            out = fn(p, *args)
    except Exception as exc:  # any backend failure means: run eagerly
        msg = str(exc).splitlines()[0] if str(exc) else ""
        _fallback(f"{type(exc).__name__}: {msg}"[:300])
        return None
    if first:
        _state["seen"].add(sig)
        _state["seconds"] += time.perf_counter() - t0
    return out

