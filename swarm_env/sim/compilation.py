"""Compilation in one place: torch's compile caches, ahead-of-time packages, compiled decisions.

The environments' decision (:meth:`swarm_env.sim.simulator.Simulator.decide` with ``compiled=True``:
``n`` physics steps and the observation readout as one pure function of tensors) is compiled here,
and the compiled all-pairs kernel (:mod:`swarm_env.sim.kernels.compiled`) uses the cache helpers:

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
* :func:`compiled_decision`: the decision described by a :class:`DecisionSpec`, from a package where
  one can be loaded or built, else through ``torch.compile``, else None (the caller runs it eagerly,
  after one warning). The pure function itself is the physics' (:func:`swarm_env.sim.physics.decision_function`):
  this module compiles functions of tensors and knows nothing of the state they stand for.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import getpass
import hashlib
import importlib
import inspect
import json
import logging
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import types
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..files import private_dir, trusted_file

__all__ = ["AotRunner", "DecisionSpec", "aot_enabled", "aot_package_path", "background_builds_enabled",
           "build_aot_package", "cache_scope", "compile_cache_dir", "compiled_decision", "decision_compile_seconds",
           "load_aot_package", "missing_compiler", "reset_compiled_decisions", "slow_compile_notice",
           "wait_for_packages"]

log = logging.getLogger("swarm_env")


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

# -- ahead-of-time packages (the environments' decision) -------------------------------------------
# Bump when the package layout or the meaning of the key changes: older packages are then ignored.
_AOT_FORMAT = 2  # 2: built for one thread whatever torch's thread count (no longer in the key)


def _read_sources_digest() -> str:
    """SHA-256 of every module of this package as it is on disk now (2 ms).

    All of them rather than a list of the decision's own modules (physics, simulator, rng, the
    readouts), so that a new dependency can never leave a stale package in use; an edit anywhere in
    the package costs one rebuild per configuration.
    """
    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]  # the swarm_env package, every room of it
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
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
    ``extra_files``, the torch build, the Python version and the CPU (model and flags). Not torch's
    thread count: inductor's C++ kernels fix their OpenMP thread count at build time, so every package
    is built for one thread (:func:`build_aot_package`), and one package serves every thread count
    (a decision of one or a few engagements is far too small for a parallel region to pay).
    """
    if not _aot["enabled"]:
        return None
    h = hashlib.sha256()
    for part in (f"swarm_env aot {_AOT_FORMAT}", description, _sources_digest(), torch.__version__,
                 str(getattr(torch.version, "git_version", "")), sys.version, _cpu_fingerprint()):
        h.update(part.encode() + b"\0")
    for f in extra_files:
        h.update(Path(f).read_bytes() + b"\0")
    return compile_cache_dir() / "aot" / f"decision-{h.hexdigest()[:40]}.pt2"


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
    trusted (:func:`swarm_env.files.trusted_file`) or torch cannot load it (then it is removed, to be rebuilt)."""
    if not path.exists() or not trusted_file(path):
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


@contextlib.contextmanager
def _private_temp_dir() -> Iterator[Path]:
    """A new private folder as the temp directory of the block (``tempfile`` and ``$TMPDIR``, which the
    C++ compiler inductor runs reads too), deleted with everything in it afterwards: AOTInductor leaves
    an ``aotinductor_*`` folder of some megabytes in the temp directory per build."""
    path = Path(tempfile.mkdtemp(prefix="swarm_env-aot-"))
    old_tempdir, old_env = tempfile.tempdir, os.environ.get("TMPDIR")
    tempfile.tempdir = str(path)
    os.environ["TMPDIR"] = str(path)
    try:
        yield path
    finally:
        tempfile.tempdir = old_tempdir
        if old_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = old_env
        shutil.rmtree(path, ignore_errors=True)


# one thread (see aot_package_path); no precompiled headers: inductor keeps them (some 280 MB) in
# <temp dir>/torchinductor_<user>, a folder fixed when its code cache is imported, whatever the temp
# directory of the build (so a build leaves nothing behind; each build compiles the headers it includes)
_BUILD_OPTIONS = {"cpp.threads": 1, "cpp_cache_precompile_headers": False}


def build_aot_package(fn: Callable[..., tuple[torch.Tensor, ...]], args: Sequence[torch.Tensor], path: Path) -> None:
    """Export ``fn`` (a pure function of tensors, traced at ``args``' shapes) and compile it into the
    package ``path`` (written atomically; the directory is created private). Raises on any failure.

    The kernels are built for one thread (inductor's ``cpp.threads = 1``: no OpenMP region, whatever
    torch's thread count), so the package is valid and the same for every thread count; the build
    runs in a private temp directory that is deleted afterwards, without precompiled headers (which
    inductor would keep in the temp directory).
    """
    import torch._inductor
    import torch._inductor.config as inductor_config

    class Decision(torch.nn.Module):
        def forward(self, *a):
            return fn(*a)

    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if not private_dir(path.parent):
        raise PermissionError(f"{path.parent} is not a directory of this user's that only it can write")
    _check_sources_unchanged()
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.pt2")
    try:
        with (warnings.catch_warnings(), torch.no_grad(), _private_temp_dir(),
              inductor_config.patch(_BUILD_OPTIONS)):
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


# -- compiled decisions (Simulator.decide / step_many with compiled=True) ---------------------------
@dataclass(frozen=True)
class DecisionSpec:
    """What identifies one compiled decision: its cache key, and what its package's key describes.

    ``params`` is the physics constants (a frozen dataclass), ``n`` the physics steps of the decision,
    ``grad`` whether a gradient flows through it, ``readout`` the environment's readout (a frozen
    dataclass, hashed by value) or None (``step_many``).
    """

    params: Any
    mode: str
    n: int
    batch_size: int
    n_attackers: int
    n_defenders: int
    dtype: torch.dtype
    device: torch.device
    grad: bool
    readout: Any = None

    def describe(self) -> str:
        return f"the decision step ({self.n} physics steps, batch {self.batch_size}, {self.mode})"


# one compiled function per spec; "failed" disables compilation for the process
# "loaded" / "built": first calls served by an ahead-of-time package loaded from the cache / built now
# "builds": background builds by spec (:class:`_Build`); "eager": specs whose background build failed
# (eager for the rest of the process); "switched": decisions that moved from eager to a background-built package
_decisions: dict = {"fns": {}, "seconds": 0.0, "failed": None, "loaded": 0, "built": 0, "aot_notice": False,
                    "builds": {}, "eager": set(), "switched": 0}


def decision_compile_seconds() -> float:
    """Wall time of the first call of every compiled decision function (compilation included), this process."""
    return _decisions["seconds"]


def decision_counts() -> dict[str, int]:
    """This process's compiled decisions: packages ``loaded`` from the cache, ``built`` in the foreground,
    ``building`` in the background now, ``switched`` from eager to a background-built package, and
    ``eager`` (configurations that run eagerly for good, their build having failed)."""
    return {"loaded": _decisions["loaded"], "built": _decisions["built"], "switched": _decisions["switched"],
            "building": sum(1 for b in _decisions["builds"].values() if b.owner == os.getpid()),
            "eager": len(_decisions["eager"])}


def reset_compiled_decisions() -> None:
    """Forget the compiled decision functions and any failure (the next compiled call compiles again)."""
    _decisions.update(fns={}, seconds=0.0, failed=None, loaded=0, built=0, aot_notice=False, builds={}, eager=set(),
                      switched=0)


def _own_code(fn: Callable, spec: DecisionSpec) -> Callable:
    """``fn`` with a code object of its own: dynamo caches compilations per code object (with a
    recompile limit), and every spec here is a separate specialisation."""
    tag = f"_decision_{spec.mode}_{spec.n}_{len(_decisions['fns'])}"
    code = fn.__code__.replace(co_name=tag, co_qualname=tag)
    return types.FunctionType(code, fn.__globals__, tag, fn.__defaults__, fn.__closure__)


@functools.lru_cache(maxsize=256)
def _contiguous_strides(shape: tuple[int, ...]) -> tuple[int, ...]:
    strides, step = [], 1
    for d in reversed(shape):
        strides.append(step)
        step *= max(d, 1)
    return tuple(reversed(strides))


class _CanonicalStrides:
    """A ``torch.compile``'d decision called with every argument in the strides of a fresh contiguous
    tensor: Dynamo guards on strides, size-1 dimensions included, and the decision's own outputs
    (views of wider buffers, such as ``log_def`` of the (B, M + 1) defender columns; at B = 1
    "contiguous" but with another stride) and the reset's evaluation differ there, which recompiled
    the function at the second decision (2 s with a warm cache, a whole compilation with a cold one)."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def __call__(self, *args: torch.Tensor):
        return self.fn(*(a if a.stride() == _contiguous_strides(tuple(a.shape))
                         else a.clone(memory_format=torch.contiguous_format) for a in args))


def _decision_fallback(reason: str) -> None:
    _decisions["failed"] = reason
    warnings.warn(f"torch.compile of the decision step (Simulator.step_many) is unavailable ({reason}); "
                  "running it eagerly", RuntimeWarning, stacklevel=4)


def compiled_decision(spec: DecisionSpec, args: tuple[torch.Tensor, ...],
                      make: Callable[[], Callable[..., tuple[torch.Tensor, ...]]]) -> tuple[torch.Tensor, ...] | None:
    """The outputs of the decision ``spec`` at ``args`` by its compiled function; None means: run it eagerly.

    ``make()`` builds the pure function of the decision (called on the first use of a spec only).
    """
    if _decisions["failed"] is not None:
        return None
    if not hasattr(torch, "compile") or os.environ.get("SWARM_NO_COMPILE"):
        _decision_fallback("torch.compile missing" if not hasattr(torch, "compile") else "SWARM_NO_COMPILE is set")
        return None
    fn = _decisions["fns"].get(spec)
    if fn is not None:
        try:
            return fn(*args)
        except Exception as exc:  # a recompilation (new guards) that failed: run eagerly
            msg = str(exc).splitlines()[0] if str(exc) else ""
            _decision_fallback(f"{type(exc).__name__}: {msg}"[:300])
            return None
    if spec in _decisions["eager"]:
        return None
    build = _decisions["builds"].get(spec)
    if build is not None and build.owner == os.getpid():  # (a forked child starts its own, below)
        runner = build.poll(args)
        if runner is None:
            return None  # still building (or just failed): this decision eagerly
        _decisions["builds"].pop(spec, None)
        _decisions["fns"][spec] = runner
        _decisions["switched"] += 1
        return runner(*args)
    t0 = time.perf_counter()
    first = _first_decision(spec, args, make)
    if first is None:
        return None
    fn, out = first
    _decisions["fns"][spec] = fn
    _decisions["seconds"] += time.perf_counter() - t0
    return out


def _first_decision(spec: DecisionSpec, args: tuple, make: Callable):
    """(function, outputs) of the first call of a spec, or None (fallen back to eager, warned once).

    The environments' decision (a readout, no gradient, CPU) runs from an ahead-of-time package,
    loaded from the cache (milliseconds, and no C++ compiler needed) or built and stored there;
    everything else, and a package that cannot be built, through ``torch.compile``.
    """
    path = _package_path(spec) if not spec.grad and spec.device.type == "cpu" else None
    if path is not None:
        runner = load_aot_package(path, args)
        if runner is not None:
            try:
                out = runner(*args)
                _decisions["loaded"] += 1
                return runner, out
            except Exception as exc:  # a package that loads but cannot run: build it again
                _aot_notice(f"running {path.name} failed", exc)
        if background_builds_enabled() and _start_background_build(spec, path, args, make):
            return None  # this decision eagerly; compiled_decision polls the build from the next one on
    missing = missing_compiler(spec.device)
    if missing is not None:  # fall back at once, not after tracing the decision
        _decision_fallback(missing)
        return None
    what = spec.describe()
    fn = _own_code(make(), spec)
    if path is not None:
        with cache_scope(), slow_compile_notice(what):
            try:
                build_aot_package(fn, args, path)
                runner = load_aot_package(path, args)
                if runner is None:
                    raise RuntimeError(f"the package {path} it wrote could not be loaded")
                out = runner(*args)
                _decisions["built"] += 1
                return runner, out
            except Exception as exc:  # export or AOT compilation failed: torch.compile below
                _aot_notice("building the ahead-of-time package failed", exc)
    # inductor's C++ wrapper (no Python per kernel launch: the point at small batches) for
    # inference; its default Python wrapper where gradients are needed or the C++ one fails
    tries = ([{"cpp_wrapper": True}] if not spec.grad and spec.device.type == "cpu" else []) + [None]
    with cache_scope(), slow_compile_notice(what):
        for i, options in enumerate(tries):
            compiled = _CanonicalStrides(torch.compile(fn, fullgraph=True, dynamic=False, options=options))
            try:
                return compiled, compiled(*args)
            except Exception as exc:  # any tracing or backend failure: the next try, at last eager
                if i + 1 < len(tries):
                    fn = _own_code(make(), spec)
                    continue
                msg = str(exc).splitlines()[0] if str(exc) else ""
                _decision_fallback(f"{type(exc).__name__}: {msg}"[:300])
                return None
    return None


def _package_path(spec: DecisionSpec):
    """The ahead-of-time package of this decision (see :func:`aot_package_path`), or None where the
    decision is not packaged: no readout (``step_many``), or a readout whose value does not identify
    it (not a frozen dataclass with a plain repr, or its class has no source file)."""
    readout = spec.readout
    if readout is None or not aot_enabled():
        return None
    cls = type(readout)
    params = getattr(cls, "__dataclass_params__", None)
    text = repr(readout)
    if params is None or not params.frozen or " at 0x" in text:
        return None
    try:
        source = inspect.getsourcefile(cls)
    except TypeError:
        source = None
    if source is None:
        return None
    desc = repr((repr(spec.params), spec.mode, spec.n, spec.batch_size, spec.n_attackers, spec.n_defenders,
                 str(spec.dtype), str(spec.device), f"{cls.__module__}.{cls.__qualname__}", text))
    try:
        return aot_package_path(desc, [source])
    except OSError:
        return None


def _aot_notice(what: str, exc: Exception) -> None:
    """One logged notice per process that the ahead-of-time package path is not working here."""
    if _decisions["aot_notice"]:
        return
    _decisions["aot_notice"] = True
    msg = str(exc).splitlines()[0] if str(exc) else ""
    log.warning("swarm_env: %s (%s: %s); using torch.compile instead", what, type(exc).__name__, msg[:300])


# -- background builds: eager at once, compiled when the package is ready ----------------------------
# The environments' decision is never waited for: the first compiled call of a spec with no package in
# the cache starts a separate Python process that builds it (a process, not a thread: export and
# inductor hold the GIL for seconds at a time, and the C++ compiler would compete with the stepping
# thread for it), niced, with its own private temp directory. The caller runs the decision eagerly
# meanwhile; compiled_decision looks for the package (a stat, at most every ``poll`` seconds) before each
# decision and, once it is there, loads it and runs every later decision from it. Several processes
# (``gymnasium.make_vec(vectorization_mode="async")``, a sweep) asking for the same package: their
# builders take a lock on the package, the first builds, the others find the package and exit.
_background: dict = {"poll": 0.25, "python": sys.executable}

_BUILDER = r"""
import fcntl, os, shutil, signal, sys
job, lock_path, package = sys.argv[1], sys.argv[2], sys.argv[3]
signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # killed: still remove the temp directory
status = 1
try:
    with open(lock_path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process's build of this package first
        if os.path.exists(package):
            status = 0
        else:
            from swarm_env.sim.compilation import _build_from_job
            status = _build_from_job(job)
        if status == 0:  # the package is there: whoever takes the lock later finds it (no lock file kept)
            try:
                os.unlink(lock_path)
            except OSError:
                pass
    sys.exit(status)
finally:
    shutil.rmtree(job, ignore_errors=True)  # the job and the build's temp directory
"""


def background_builds_enabled() -> bool:
    """Whether a compiled decision with no package in the cache runs eagerly while its package is built in
    the background (the default), rather than waiting for the build (the environment variable
    ``SWARM_COMPILE_WAIT=1``: compiled from the first decision, after the build)."""
    return os.environ.get("SWARM_COMPILE_WAIT", "") in ("", "0")


def wait_for_packages(timeout: float | None = None) -> bool:
    """Wait until this process's background builds have ended (built or failed); the next decision of
    each configuration then runs from its package. True when none is left running after ``timeout``
    seconds (None: no limit)."""
    end = None if timeout is None else time.monotonic() + timeout
    for build in list(_decisions["builds"].values()):
        if build.owner != os.getpid() or build.proc is None:
            continue
        try:
            build.proc.wait(None if end is None else max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            return False
        build.next_poll = 0.0
    return True


def _encode(v: Any) -> Any:
    """A value of a decision's description as JSON: None, bool, int, str, float (exactly, as hex),
    tuples, torch dtypes and devices, and dataclasses of this package (by class name and fields)."""
    if v is None or isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, float):
        return {"float": v.hex()}
    if isinstance(v, torch.dtype):
        return {"dtype": str(v).removeprefix("torch.")}
    if isinstance(v, torch.device):
        return {"device": str(v)}
    if isinstance(v, tuple):
        return {"tuple": [_encode(x) for x in v]}
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        cls = type(v)
        return {"dataclass": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: _encode(getattr(v, f.name)) for f in dataclasses.fields(v) if f.init}}
    raise TypeError(f"cannot describe a {type(v).__name__} to a builder process")


def _resolve(name: str) -> Any:
    """``module:qualname`` of this package (nothing else is imported)."""
    module, _, qualname = name.partition(":")
    if module != "swarm_env" and not module.startswith("swarm_env."):
        raise ValueError(f"{name}: only names of swarm_env are resolved")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _decode(v: Any) -> Any:
    if not isinstance(v, dict):
        return [_decode(x) for x in v] if isinstance(v, list) else v
    if "float" in v:
        return float.fromhex(v["float"])
    if "dtype" in v:
        dtype = getattr(torch, v["dtype"])
        if not isinstance(dtype, torch.dtype):
            raise ValueError(f"not a torch dtype: {v['dtype']!r}")
        return dtype
    if "device" in v:
        return torch.device(v["device"])
    if "tuple" in v:
        return tuple(_decode(x) for x in v["tuple"])
    cls = _resolve(v["dataclass"])
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"{v['dataclass']} is not a dataclass")
    return cls(**{k: _decode(x) for k, x in v["fields"].items()})


def _decode_spec(fields: dict) -> DecisionSpec:
    return DecisionSpec(**{k: _decode(v) for k, v in fields.items()})


def _describe_job(spec: DecisionSpec, make: Callable) -> dict | None:
    """What a builder process needs to build ``spec``'s package (JSON), or None where ``make`` or the
    spec cannot be described exactly: ``make`` must be a ``functools.partial`` of a function of this
    package, and every value must come back equal (and with the same repr) from its description."""
    if not isinstance(make, functools.partial) or make.keywords:
        return None
    func = make.func
    name = f"{getattr(func, '__module__', '')}:{getattr(func, '__qualname__', '')}"
    try:
        if _resolve(name) is not func:
            return None
        fields = {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}
        job = {"spec": {k: _encode(v) for k, v in fields.items()}, "make": name, "make_args": _encode(tuple(make.args))}
        back = json.loads(json.dumps(job))
        spec_back, args_back = _decode_spec(back["spec"]), _decode(back["make_args"])
    except Exception:  # an object with no exact description: the build in this process
        return None
    if spec_back != spec or repr(spec_back) != repr(spec) or args_back != tuple(make.args) \
            or repr(args_back) != repr(tuple(make.args)):
        return None
    return job


def _what(spec: DecisionSpec) -> str:
    view = getattr(spec.readout, "view", None)
    return spec.describe() + (f", {view} view" if isinstance(view, str) else "")


class _Build:
    """One background build of this process: its builder process and the package it will write."""

    def __init__(self, spec: DecisionSpec, path: Path, proc: subprocess.Popen | None, job_dir: Path,
                 log_path: Path) -> None:
        self.spec, self.path, self.proc, self.job_dir, self.log_path = spec, path, proc, job_dir, log_path
        self.owner = os.getpid()
        self.started = time.monotonic()
        self.next_poll = 0.0

    def poll(self, args: Sequence[torch.Tensor]) -> AotRunner | None:
        """The loaded package when it is there (then the build is over); None while it is being built
        (looked for at most every ``poll`` seconds) or when the build failed (then the spec runs
        eagerly for the rest of the process, after one notice)."""
        now = time.monotonic()
        if now < self.next_poll:
            return None
        self.next_poll = now + _background["poll"]
        ended = self.proc is None or self.proc.poll() is not None  # before the package: no race with its write
        if self.path.exists():
            runner = load_aot_package(self.path, args)
            if runner is not None:
                self._finish()
                log.info("swarm_env: %s now runs compiled (package built in the background in %.0f s)",
                         _what(self.spec), time.monotonic() - self.started)
                return runner
            return self._fail("the package it wrote could not be loaded")
        if ended:
            return self._fail(self._log_tail() or f"the builder exited with status {self.proc.returncode}")
        return None

    def _log_tail(self) -> str:
        try:
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1][:300] if lines else ""

    def _finish(self) -> None:
        shutil.rmtree(self.job_dir, ignore_errors=True)  # (the builder removes it; here if it was killed)
        with contextlib.suppress(OSError):
            self.log_path.unlink()
        _decisions["builds"].pop(self.spec, None)

    def _fail(self, why: str) -> None:
        log.warning("swarm_env: the background build of %s failed (%s); it runs eagerly in "
                    "this process (the same results to float rounding, slower). `swarm warmup` builds it in the "
                    "foreground and shows the whole error.", _what(self.spec), why)
        self._finish()
        _decisions["eager"].add(self.spec)
        return None


def _site_dirs() -> set[str]:
    import site

    dirs = set(getattr(site, "getsitepackages", list)())
    with contextlib.suppress(Exception):
        dirs.add(site.getusersitepackages())
    return {str(Path(d).resolve()) for d in dirs}


def _start_background_build(spec: DecisionSpec, path: Path, args: Sequence[torch.Tensor], make: Callable) -> bool:
    """Start the builder process of ``spec``'s package (see the section's comment); False where it cannot
    be described to another process (the caller builds it here instead)."""
    job = _describe_job(spec, make)
    if job is None:
        return False
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not private_dir(path.parent):
            return False
        job_dir = Path(tempfile.mkdtemp(prefix="swarm_env-aot-"))  # private (0700): the job, then the build's temp
        torch.save([a.detach().contiguous().clone() for a in args], job_dir / "args.pt")
        job["path"] = str(path)
        (job_dir / "job.json").write_text(json.dumps(job))
        log_path = path.with_name(f".{path.stem}.{os.getpid()}.log")
        env = {**os.environ, "TMPDIR": str(job_dir)}
        env.pop("SWARM_NO_COMPILE", None)
        root = str(Path(__file__).resolve().parents[2])  # the folder holding this swarm_env
        if root not in _site_dirs():  # a checkout (the builder runs elsewhere): it must import this one
            env["PYTHONPATH"] = os.pathsep.join([root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
        with open(log_path, "wb") as out:
            proc = subprocess.Popen([_background["python"], "-c", _BUILDER, str(job_dir), str(path) + ".lock", str(path)],
                                    stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env,
                                    cwd=str(job_dir), start_new_session=True)
    except (OSError, TypeError, RuntimeError) as exc:
        _aot_notice("starting the background build failed", exc)
        return False
    _decisions["builds"][spec] = _Build(spec, path, proc, job_dir, log_path)
    log.warning(
        "swarm_env: stepping eagerly; compiling %s in the background (process %d; once per configuration, "
        "minutes on CPU; the package is cached in %s for later processes). This environment switches to it when "
        "it is ready (the same results to float rounding). `swarm warmup` builds packages ahead; "
        "SWARM_COMPILE_WAIT=1 waits for the build instead; compile=False stays eager.",
        _what(spec), proc.pid, path.parent)
    return True


def _build_from_job(job_dir: str) -> int:
    """The builder process (:data:`_BUILDER`): build the package the job describes; the exit status
    (0: built and checked against the eager function) and the log say how it went."""
    with contextlib.suppress(OSError, AttributeError):
        os.nice(10)  # the stepping process first
    torch.set_num_threads(1)
    job = json.loads((Path(job_dir) / "job.json").read_text())
    spec = _decode_spec(job["spec"])
    path = _package_path(spec)
    if path is None or str(path) != job["path"]:
        print(f"the key of this build ({path}) is not the one asked for ({job['path']}): swarm_env's sources, "
              "torch or the cache folder differ between the two processes", flush=True)
        return 3
    missing = missing_compiler(spec.device)
    if missing is not None:
        print(missing, flush=True)
        return 4
    make = functools.partial(_resolve(job["make"]), *_decode(job["make_args"]))
    args = torch.load(Path(job_dir) / "args.pt", weights_only=True)
    fn = _own_code(make(), spec)
    t0 = time.perf_counter()
    with cache_scope():
        build_aot_package(fn, args, path)
    runner = load_aot_package(path, args)
    if runner is None:
        print(f"the package {path} could not be loaded after its build", flush=True)
        return 5
    with torch.no_grad():
        got, want = runner(*args), fn(*args)
    bad = _mismatch(got, want)
    if bad:
        with contextlib.suppress(OSError):
            path.unlink()
        print(f"the built package disagrees with the eager decision ({bad}); removed", flush=True)
        return 6
    print(f"built {path} in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


def _mismatch(got: Sequence[torch.Tensor], want: Sequence[torch.Tensor], rtol: float = 1e-4) -> str | None:
    """Where the package's outputs differ from the eager function's beyond float rounding (float outputs
    within ``rtol`` of each output's scale, everything else exactly), or None."""
    if len(got) != len(want):
        return f"{len(got)} outputs, {len(want)} expected"
    for i, (g, w) in enumerate(zip(got, want)):
        if g.shape != w.shape or g.dtype != w.dtype:
            return f"output {i}: {tuple(g.shape)} {g.dtype}, expected {tuple(w.shape)} {w.dtype}"
        if not w.is_floating_point():
            if not torch.equal(g, w):
                return f"output {i} differs"
            continue
        fin = torch.isfinite(w)
        if not torch.equal(fin, torch.isfinite(g)) or not torch.equal(g[~fin], w[~fin]):
            return f"output {i}: non-finite entries differ"
        if fin.any():
            scale = float(w[fin].abs().max().clamp(min=1.0))
            err = float((g[fin] - w[fin]).abs().max())
            if err > rtol * scale:
                return f"output {i}: max difference {err:.3g} at scale {scale:.3g}"
    return None
