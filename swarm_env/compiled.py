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
* :func:`aot_package_path`, :func:`build_aot_package`, :func:`load_aot_package`: the environments'
  decision as an ahead-of-time package (``torch.export`` of the pure function, compiled by
  ``torch._inductor.aoti_compile_and_package`` into ``<cache dir>/aot/decision-<key>.pt2``). A later
  process loads the package's shared library directly (torch's C++ package loader: no Dynamo, no
  inductor import) in milliseconds, where a warm ``torch.compile`` re-traces the decision for seconds.
  The key hashes everything the compiled code depends on (see :func:`aot_package_path`); a package is
  loaded only from a directory and file owned by the user and writable by nobody else.
"""

from __future__ import annotations

import contextlib
import getpass
import hashlib
import logging
import os
import platform
import re
import stat
import sys
import tempfile
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch

from . import physics
from .physics import Evaluation, Params

__all__ = ["AotRunner", "aot_package_path", "build_aot_package", "cache_scope", "compile_available",
           "compile_cache_dir", "compile_seconds", "compiled_all_pairs", "load_aot_package", "missing_compiler",
           "reset_compiled", "slow_compile_notice"]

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


def _torch_default_cache_dir() -> str:
    """torch's own default for ``$TORCHINDUCTOR_CACHE_DIR`` (``<temp dir>/torchinductor_<user>``).

    From inductor when it is imported already; else by the same rule, since importing inductor costs
    seconds, more than loading a cached decision package.
    """
    mod = sys.modules.get("torch._inductor.runtime.cache_dir_utils")
    if mod is not None:
        try:
            return mod.default_cache_dir()
        except Exception:  # another torch layout: the rule below
            pass
    try:
        user = getpass.getuser()
    except (KeyError, ModuleNotFoundError, OSError):
        user = f"uid_{os.getuid()}" if hasattr(os, "getuid") else "unknown_user"
    return os.path.join(tempfile.gettempdir(), "torchinductor_" + re.sub(r'[\\/:*?"<>|]', "_", user))


def _user_cache_dir() -> str | None:
    """``$TORCHINDUCTOR_CACHE_DIR`` when the user chose it (torch itself sets it to its default when it
    first compiles, and a child process inherits that)."""
    env = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if not env:
        return None
    if os.path.abspath(env) == os.path.abspath(_torch_default_cache_dir()):
        return None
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
    compilation (about a minute on a 2-core CPU; milliseconds for a cached package and a few seconds
    for a warm ``torch.compile``, when nothing is shown).
    """
    if _notice["shown"]:
        yield
        return

    def tell() -> None:
        _notice["shown"] = True
        where = compile_cache_dir()
        log.warning(
            "swarm_env: compiling %s (once per configuration: up to a minute or two on CPU the first time, "
            "then cached in %s for later processes). Pass compile=False or set SWARM_NO_COMPILE=1 to run "
            "eagerly.", what, where)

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


# -- ahead-of-time packages (the environments' decision) -------------------------------------------
# Bump when the package layout or the meaning of the key changes: older packages are then ignored.
_AOT_FORMAT = 1


def _read_sources_digest() -> str:
    """SHA-256 of every module of this package as it is on disk now (2 ms).

    All of them rather than a list of the decision's own modules (physics, simulator, rng, the
    readouts), so that a new dependency can never leave a stale package in use; an edit anywhere in
    the package costs one rebuild per configuration.
    """
    h = hashlib.sha256()
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


# "enabled": packages are used (the tests of the torch.compile path turn them off); "sources": the
# digest of the package's modules when this process imported them (the code it runs), taken at import
_aot: dict = {"enabled": True, "sources": _read_sources_digest()}


def _sources_digest() -> str:
    return _aot["sources"]


def _cpu_fingerprint() -> str:
    """The CPU model and its instruction-set flags (inductor builds for the vector ISA it finds here)."""
    lines = []
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("model name", "flags", "Features", "CPU part")):
                    lines.append(line.strip())
                elif not line.strip() and lines:
                    break  # the first processor's block is enough
    except OSError:
        pass
    return "\n".join([platform.machine(), platform.processor(), *lines])


def aot_package_path(description: str, extra_files: Sequence[str | os.PathLike] = ()) -> Path | None:
    """Where the package of the function described by ``description`` lives (None: no usable cache dir).

    ``description`` must name everything the traced function depends on beyond code (the caller's
    constants, shapes, dtypes, device); the key adds the source of this package's modules and of
    ``extra_files``, the torch build, the Python version, the CPU (model and flags) and torch's
    thread count (inductor's C++ kernels fix their OpenMP thread count at build time).
    """
    if not _aot["enabled"]:
        return None
    h = hashlib.sha256()
    for part in (f"swarm_env aot {_AOT_FORMAT}", description, _sources_digest(), torch.__version__,
                 str(getattr(torch.version, "git_version", "")), sys.version, _cpu_fingerprint(),
                 f"threads={torch.get_num_threads()}"):
        h.update(part.encode() + b"\0")
    for f in extra_files:
        h.update(Path(f).read_bytes() + b"\0")
    return compile_cache_dir() / "aot" / f"decision-{h.hexdigest()[:40]}.pt2"


def _private_dir(path: Path) -> bool:
    """``path`` is a real directory owned by the user, writable by nobody else (or not checkable here)."""
    if not hasattr(os, "getuid"):
        return True
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o022


def _trusted_file(path: Path) -> bool:
    """A package is loaded (its shared library runs) only if it is a regular file (not a link), owned
    by the user and writable by nobody else, in a directory of the same kind."""
    if not hasattr(os, "getuid"):
        return path.is_file()
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        return False
    return _private_dir(path.parent)


class AotRunner:
    """A loaded package: ``runner(*tensors) -> tuple of tensors``.

    Calls check the arguments' shapes, dtypes and devices against the example they were compiled for
    (the package's C++ code reads raw memory and checks nothing itself) and raise ``ValueError`` on a
    mismatch; arguments that are not contiguous (the layout the code reads) are copied first.
    """

    def __init__(self, loader, signature: tuple) -> None:
        self._loader = loader
        self.signature = signature

    @staticmethod
    def signature_of(args: Sequence[torch.Tensor]) -> tuple:
        return tuple((tuple(a.shape), a.dtype, a.device) for a in args)

    def __call__(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        sig = self.signature
        if len(args) != len(sig) or any(a.shape != s[0] or a.dtype is not s[1] or a.device != s[2]
                                        for a, s in zip(args, sig)):
            raise ValueError("arguments do not match the ahead-of-time package's signature")
        return tuple(self._loader.run([a if a.is_contiguous() else a.contiguous() for a in args]))


def load_aot_package(path: Path, args: Sequence[torch.Tensor]) -> AotRunner | None:
    """The package at ``path`` for arguments like ``args``; None when there is none, it is not
    trusted (see :func:`_trusted_file`) or torch cannot load it (then it is removed, to be rebuilt)."""
    if not path.exists() or not _trusted_file(path):
        return None
    loader_type = getattr(getattr(torch._C, "_aoti", None), "AOTIModelPackageLoader", None)
    try:
        if loader_type is not None:  # torch's C++ loader: no import of inductor (a second or more)
            loader = loader_type(str(path), "model", False, 1, -1)
        else:
            from torch._inductor import aoti_load_package

            loader = aoti_load_package(str(path)).loader
    except Exception as exc:  # truncated, from another build of torch...: build it again
        log.debug("swarm_env: ignoring the package %s (%s: %s)", path, type(exc).__name__, exc)
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    return AotRunner(loader, AotRunner.signature_of(args))


def _check_sources_unchanged() -> None:
    """The key names the sources on disk at import; a package built from code edited since would be
    stored under a key it does not match (the code this process runs is the imported one)."""
    if _read_sources_digest() != _aot["sources"]:
        raise RuntimeError("the modules of swarm_env changed on disk since this process imported them")


def build_aot_package(fn: Callable[..., tuple[torch.Tensor, ...]], args: Sequence[torch.Tensor], path: Path) -> None:
    """Export ``fn`` (a pure function of tensors, traced at ``args``' shapes) and compile it into the
    package ``path`` (written atomically; the directory is created private). Raises on any failure."""
    import torch._inductor

    class Decision(torch.nn.Module):
        def forward(self, *a):
            return fn(*a)

    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if not _private_dir(path.parent):
        raise PermissionError(f"{path.parent} is not a directory of this user's that only it can write")
    _check_sources_unchanged()
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.pt2")
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # torch's own deprecation notices while exporting
            ep = torch.export.export(Decision(), tuple(args), strict=False)
            torch._inductor.aoti_compile_and_package(ep, package_path=str(tmp))
        _check_sources_unchanged()  # (an edit during the build)
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def aot_enabled() -> bool:
    """Whether decisions may run from ahead-of-time packages (the tests of the torch.compile path turn it off)."""
    return _aot["enabled"] and hasattr(torch, "export")
