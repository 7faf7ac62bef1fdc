"""``torch.compile`` of the all-pairs kernel, with an eager fallback.

The all-pairs evaluation (:func:`swarm_env.physics.evaluate_all_pairs`) is a short chain of
elementwise passes over (chunk, N, N + M) pair matrices around two batched matrix products;
inductor fuses the passes into a few loops (C++/OpenMP on CPU, Triton on GPU), which saves memory
traffic. The per-chunk kernel is compiled once per process (``dynamic=False``: one specialisation
per chunk shape and dtype, cached by torch) and used by :func:`compiled_all_pairs`.

Compilation needs a C++ compiler on CPU (gcc) and takes tens of seconds the first time; when it
is unavailable or fails, :func:`compiled_all_pairs` warns once and runs the eager kernel, so
results never depend on whether compilation worked (they agree to float rounding). Enable it with
the scenario field ``compile_kernel: true``; ``benchmarks/bench_scale.py`` reports eager against
compiled and the compile time.
"""

from __future__ import annotations

import os
import time
import warnings

import torch

from . import physics
from .physics import Evaluation, Params

__all__ = ["compile_available", "compile_seconds", "compiled_all_pairs", "reset_compiled"]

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


def _kernel():
    if _state["fn"] is None:
        _state["fn"] = torch.compile(physics._evaluate, dynamic=False, fullgraph=False)
    return _state["fn"]


def _fallback(reason: str) -> None:
    _state["failed"] = reason
    warnings.warn(f"torch.compile of the all-pairs kernel is unavailable ({reason}); running it eagerly",
                  RuntimeWarning, stacklevel=3)


def _compiled_chunk(p: Params, *args) -> Evaluation:
    if _state["failed"] is not None:
        return physics._evaluate(p, *args)
    fn = _kernel()
    sig = (p, *((a.shape, a.dtype, a.device, a.requires_grad) for a in args))
    first = sig not in _state["seen"]
    t0 = time.perf_counter()
    try:
        out = fn(p, *args)
    except Exception as exc:  # any backend failure means: run eagerly
        msg = str(exc).splitlines()[0] if str(exc) else ""
        _fallback(f"{type(exc).__name__}: {msg}"[:300])
        return physics._evaluate(p, *args)
    if first:
        _state["seen"].add(sig)
        _state["seconds"] += time.perf_counter() - t0
    return out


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
    """:func:`swarm_env.physics.evaluate_all_pairs` with the per-chunk kernel compiled.

    Same arguments and result; falls back to the eager kernel (with one warning) when
    ``torch.compile`` is missing, disabled (environment variable ``SWARM_NO_COMPILE``) or fails.
    """
    if not hasattr(torch, "compile") or os.environ.get("SWARM_NO_COMPILE"):
        if _state["failed"] is None:
            _fallback("torch.compile missing" if not hasattr(torch, "compile") else "SWARM_NO_COMPILE is set")
        return physics.evaluate_all_pairs(p, x, s, h, c_att, c_def, e_att, e_def)
    return physics.evaluate_all_pairs(p, x, s, h, c_att, c_def, e_att, e_def, _kernel_fn=_compiled_chunk)
