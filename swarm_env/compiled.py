"""``torch.compile`` of the all-pairs kernel, with an eager fallback.

The all-pairs evaluation (:func:`swarm_env.physics.evaluate_all_pairs`) is a short chain of
elementwise passes over (chunk, N, N + M) pair matrices around two batched matrix products;
inductor fuses the passes into a few loops (C++/OpenMP on CPU, Triton on GPU), which saves memory
traffic. The per-chunk kernel (:func:`swarm_env.physics._evaluate_traced`: the eager kernel's
formulas without ``out=`` writes into views, so Dynamo traces it as one graph) is compiled once per
process (``dynamic=False``: one specialisation per chunk shape and dtype, cached by torch) and used
by :func:`compiled_all_pairs`; when a gradient is needed on CPU the eager kernel with its
hand-written backward runs instead (it is faster there).

Compilation needs a C++ compiler on CPU (gcc) and takes tens of seconds the first time; when it
is unavailable or fails, :func:`compiled_all_pairs` warns once and runs the eager kernel, so
results never depend on whether compilation worked (they agree to float rounding). Enable it with
the scenario field ``compile_kernel: true``; ``benchmarks/bench_scale.py`` reports eager against
compiled and the compile time.

The helpers below are shared with the compiled decision of the environments
(:meth:`swarm_env.Simulator.decide` with ``compiled=True``, on by default in every environment):

* :func:`compile_cache_dir` / :func:`cache_scope`: torch's own on-disk caches (inductor's FX graph
  cache and the AOTAutograd cache, both on by default in torch >= 2.4) are kept in
  ``$TORCHINDUCTOR_CACHE_DIR`` when it is set, else in ``~/.cache/swarm_env/torchinductor``
  (``$XDG_CACHE_HOME`` honoured) rather than torch's default under ``/tmp``, so they survive a
  reboot; the directory is set only around this package's compilations.
* :func:`missing_compiler`: inductor on CPU needs a C++ compiler; without one the fallback is
  taken at once instead of after tracing.
* :func:`slow_compile_notice`: one logged notice per process when a compilation runs long.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch

from . import physics
from .physics import Evaluation, Params

__all__ = ["cache_scope", "compile_available", "compile_cache_dir", "compile_seconds", "compiled_all_pairs",
           "missing_compiler", "reset_compiled", "slow_compile_notice"]

log = logging.getLogger("swarm_env")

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


def _user_cache_dir() -> str | None:
    """``$TORCHINDUCTOR_CACHE_DIR`` when the user chose it (torch itself sets it to its default on import)."""
    env = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if not env:
        return None
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir

        if os.path.abspath(env) == os.path.abspath(default_cache_dir()):
            return None
    except Exception:  # another torch layout: take the variable as the user's
        pass
    return env


def compile_cache_dir() -> Path:
    """Where torch's on-disk compile caches live for this package's compilations.

    ``$TORCHINDUCTOR_CACHE_DIR`` if the user set it (torch's own variable), else
    ``$XDG_CACHE_HOME/swarm_env/torchinductor`` (``~/.cache/...`` by default).
    """
    env = _user_cache_dir()
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "swarm_env" / "torchinductor"


@contextlib.contextmanager
def cache_scope() -> Iterator[Path | None]:
    """Point torch's caches at :func:`compile_cache_dir` for the block (when the user chose none).

    A user's ``TORCHINDUCTOR_CACHE_DIR`` is left alone; otherwise the variable is set for the block
    and restored after it, so the user's own ``torch.compile`` calls keep torch's default. Yields the
    directory in use (None: torch's default, where the preferred one cannot be created).
    """
    user = _user_cache_dir()
    if user:
        yield Path(user)
        return
    path = compile_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # read-only home: torch's default under the temp directory
        yield None
        return
    old = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(path)
    try:
        yield path
    finally:
        if old is None:
            os.environ.pop("TORCHINDUCTOR_CACHE_DIR", None)
        else:
            os.environ["TORCHINDUCTOR_CACHE_DIR"] = old


def missing_compiler(device: torch.device | str) -> str | None:
    """Why inductor cannot build kernels for ``device`` here (None: it may; it can still fail).

    On CPU: no working C++ compiler (inductor's own search: ``$CXX`` or ``g++``; checked with
    ``--version``). Other devices are left to the compilation itself.
    """
    if torch.device(device).type != "cpu":
        return None
    try:
        from torch._inductor import cpp_builder

        cpp_builder.get_cpp_compiler()
    except Exception as exc:  # InvalidCxxCompiler, or an inductor that cannot even be imported
        return f"no C++ compiler for inductor ({type(exc).__name__})"
    return None


_notice = {"shown": False, "delay": 3.0}


@contextlib.contextmanager
def slow_compile_notice(what: str) -> Iterator[None]:
    """Log one notice (logger ``swarm_env``, level WARNING) if the block is still compiling after a few seconds.

    Shown at most once per process, so a fresh environment does not sit silent through a cold
    compilation (about a minute on a 2-core CPU; a few seconds with a warm cache, when nothing is shown).
    """
    if _notice["shown"]:
        yield
        return

    def tell() -> None:
        _notice["shown"] = True
        where = compile_cache_dir()
        log.warning(
            "swarm_env: compiling %s with torch.compile (once per configuration and process; up to about a "
            "minute on CPU the first time, a few seconds once cached in %s). Pass compile=False or set "
            "SWARM_NO_COMPILE=1 to run eagerly.", what, where)

    timer = threading.Timer(_notice["delay"], tell)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


def _kernel():
    if _state["fn"] is None:
        _state["fn"] = torch.compile(physics._evaluate_traced, dynamic=False, fullgraph=False)
    return _state["fn"]


def _fallback(reason: str) -> None:
    _state["failed"] = reason
    warnings.warn(f"torch.compile of the all-pairs kernel is unavailable ({reason}); running it eagerly",
                  RuntimeWarning, stacklevel=3)


def _compiled_chunk(p: Params, *args) -> Evaluation:
    grad = torch.is_grad_enabled() and any(a.requires_grad for a in args)
    if _state["failed"] is not None or (grad and args[0].device.type == "cpu"):
        # a gradient on CPU: the eager kernel and its hand-written backward, 2.7x faster than
        # inductor's fused forward with AOTAutograd's backward on the 2-core machine we measured
        # (inductor's vectorised erfc is 2.3x slower than eager's; docs/performance.md)
        return physics._evaluate(p, *args)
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
