"""The fused all-pairs kernel in C (forward and backward), built at first use, loaded with ctypes.

The torch kernel of :mod:`swarm_env.sim.model` makes about a dozen passes over the (B, N, N + M) pair
arrays per evaluation and its backward as many again: on a CPU it is bound by memory traffic and by
the ~100 operator calls per chunk, not by arithmetic (docs/performance.md). ``_pairs.c`` visits
every pair once, in registers: the difference vector, 1/r, the pair weight, the force, both damage
kernels and their log-factors in one loop that the compiler vectorises (AVX2 on x86-64), and the
backward recomputes what it needs in a second such loop instead of saving pair arrays. Engagements
are split over ``torch.get_num_threads()`` POSIX threads.

It is plain C (no Python or torch headers), compiled here with the system C compiler in about a
second and cached in ``$SWARM_NATIVE_CACHE`` or ``$XDG_CACHE_HOME/swarm_env/native``
(``~/.cache/...``), keyed by the source, the compiler, its flags and the CPU's feature flags (the
build uses ``-march=native``; a home shared between different machines gets one build per CPU
type). The file is written under a temporary name and renamed, so concurrent first uses are safe.

:func:`available` says whether it is in use; without a C compiler, where the build fails, or with
``SWARM_NO_NATIVE=1``, :mod:`swarm_env.sim.model` runs its torch kernel instead (the same results to
float rounding; the test suite checks the two against each other and against the float64
reference) and :func:`status` says why. Nothing here is ever needed for correctness.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from importlib import resources
from pathlib import Path

import torch

from ..model import ERFC_CAP

__all__ = ["PairKernel", "available", "backward", "build", "cache_dir", "forward", "status"]

log = logging.getLogger("swarm_env")

_SOURCES = ("_pairs.c", "_pairs_impl.h")
_ABI = 1
_COMPILE_FLAGS = ["-O3", "-std=c99", "-fPIC", "-pthread", "-fno-math-errno", "-fno-trapping-math",
                  "-funsafe-math-optimizations", "-ffinite-math-only", "-ffp-contract=fast"]
# -ffinite-math-only lets 1/sqrt and 1/x be the vector estimates plus a Newton step; the kernel checks
# each engagement's inputs for NaN and infinity itself (on the bit patterns) and returns NaN for it.
# The compile and link steps are separate and the link has none of these flags: linking with
# -ffast-math can add crtfastmath.o, which turns on flush-to-zero for the whole process.
_LINK_FLAGS = ["-shared", "-pthread"]
_ARCH_FLAGS = ["-march=native", "-mrecip"]
# below this many pair evaluations per thread (B N (N + M)) the thread start costs more than it saves
_PAIRS_PER_THREAD = 150_000

_lock = threading.Lock()
_state: dict = {"lib": None, "tried": False, "reason": "not built yet"}


def cache_dir() -> Path:
    """Where built kernels are kept: ``$SWARM_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/swarm_env/native``."""
    env = os.environ.get("SWARM_NATIVE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "swarm_env" / "native"


def _user() -> str:
    try:
        return str(os.getuid())
    except AttributeError:  # Windows
        return os.environ.get("USERNAME", "user")


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or cc
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _cpu_signature() -> str:
    """The CPU's feature flags (what ``-march=native`` compiles for), as far as the OS tells them."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def _run(cmd: list[str]) -> tuple[bool, str]:
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as e:
        return False, str(e)
    return done.returncode == 0, (done.stderr or done.stdout).strip()


def build() -> Path:
    """Compile ``_pairs.c`` into the cache (a no-op when that build is there) and return its path.

    Raises:
        RuntimeError: no C compiler, or the compiler failed (its message included).
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (looked for $CC, cc, gcc, clang)")
    pkg = resources.files(__package__)
    src = {name: pkg.joinpath(name).read_bytes() for name in _SOURCES}
    ok, version = _run([cc, "--version"])
    key = hashlib.sha256()
    for part in (*src.values(), cc.encode(), version.encode(), repr((_COMPILE_FLAGS, _LINK_FLAGS, _variants())).encode(),
                 _cpu_signature().encode(), str(_ABI).encode(), platform.platform().encode()):
        key.update(part)
        key.update(b"\0")
    name = f"pairs-{key.hexdigest()[:20]}{'.dll' if os.name == 'nt' else '.so'}"
    out_dir = cache_dir()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        if not os.access(out_dir, os.W_OK):
            raise PermissionError(f"{out_dir} is not writable")
    except OSError as e:  # a read-only home: a private folder under the temp directory
        log.info("swarm_env: %s; building the native kernel under the temp directory", e)
        out_dir = Path(tempfile.gettempdir()) / f"swarm_env-native-{_user()}"
        out_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    lib = out_dir / name
    if lib.exists():
        return lib
    with tempfile.TemporaryDirectory(prefix="swarm-native-") as tmp:
        for name, data in src.items():
            Path(tmp, name).write_bytes(data)
        obj, so = os.path.join(tmp, "pairs.o"), os.path.join(tmp, "pairs.so")
        msg = ""
        for arch, omp in _variants():  # the fastest build this compiler makes
            ok, msg = _run([cc, *_COMPILE_FLAGS, *arch, *omp, "-c", os.path.join(tmp, "_pairs.c"), "-o", obj])
            if ok:
                ok, msg = _run([cc, *_LINK_FLAGS, *omp, obj, "-o", so, "-lm"])
            if ok:
                break
        else:
            raise RuntimeError(f"{cc} failed to build the native kernel: {msg[-2000:]}")
        fd, part = tempfile.mkstemp(dir=out_dir, prefix=".pairs-", suffix=".part")
        os.close(fd)
        shutil.copyfile(so, part)
        os.replace(part, lib)  # atomic: a concurrent first use sees either nothing or the whole file
    return lib


def _torch_uses_libgomp() -> bool:
    """Whether this process has GNU OpenMP loaded (torch's Linux wheels bundle libgomp.so.1)."""
    try:
        with open("/proc/self/maps") as f:
            return "libgomp" in f.read()
    except OSError:
        return False


def _variants() -> list[tuple[list[str], list[str]]]:
    """(arch flags, OpenMP flags) to try in order. With torch's libgomp loaded the kernel is built
    with -fopenmp: its libgomp.so.1 is then the one already loaded, and its parallel regions run on
    torch's own OpenMP threads. Otherwise (another OpenMP runtime, or none) POSIX threads."""
    omp = [["-fopenmp"], []] if _torch_uses_libgomp() else [[]]
    return [(arch, o) for arch in (_ARCH_FLAGS, []) for o in omp]


_P = ctypes.c_void_p
_I64 = ctypes.c_int64


def _load() -> ctypes.CDLL | None:
    with _lock:
        if _state["tried"]:
            return _state["lib"]
        _state["tried"] = True
        if os.environ.get("SWARM_NO_NATIVE"):
            _state["reason"] = "disabled by SWARM_NO_NATIVE"
            return None
        try:
            lib = ctypes.CDLL(str(build()))
            if lib.swarm_pairs_abi() != _ABI:
                raise RuntimeError("the cached library has another ABI version")
            for suf in ("_f32", "_f64"):
                getattr(lib, "pairs_forward" + suf).argtypes = [_P, _I64, _I64, _I64, *[_P] * 11, ctypes.c_int]
                getattr(lib, "pairs_backward" + suf).argtypes = [_P, _I64, _I64, _I64, *[_P] * 18, ctypes.c_int]
                getattr(lib, "pairs_forward" + suf).restype = ctypes.c_int
                getattr(lib, "pairs_backward" + suf).restype = ctypes.c_int
        except (OSError, RuntimeError, AttributeError) as e:
            _state["reason"] = f"unavailable: {e}"
            log.warning("swarm_env: the native pair kernel is unavailable (%s); using the torch kernel "
                        "(same results, slower). Set SWARM_NO_NATIVE=1 to skip the build.", e)
            return None
        _state["lib"], _state["reason"] = lib, "in use"
        return lib


def available() -> bool:
    """Whether the native kernel is built and loaded (builds it on the first call)."""
    return _load() is not None


def status() -> str:
    """Why the native kernel is or is not in use ("in use", "disabled by ...", "unavailable: ...")."""
    _load()
    return _state["reason"]


def _reset() -> None:
    """Forget the loaded library (tests; the next call loads or builds it again)."""
    with _lock:
        _state.update(lib=None, tried=False, reason="not built yet")


_PRM_CACHE: dict = {}


def _params(p, dtype: torch.dtype):
    """The kernel's constants as a C double array (cached per Params and dtype)."""
    key = (p, dtype)
    arr = _PRM_CACHE.get(key)
    if arr is None:
        series = dtype == torch.float32 and max(p.lambda_a, p.lambda_d) * p.dt <= 0.01
        vals = [p.alpha_i, p.d0, p.d1_sq, p.alpha_d, p.s0, p.s0_sq, p.k_leader, p.r_min_sq, p.lambda_a * p.dt,
                p.lambda_d * p.dt, p.kernel_a, p.kernel_d, ERFC_CAP[dtype], 1.0 if series else 0.0]
        arr = _PRM_CACHE[key] = (ctypes.c_double * len(vals))(*vals)
    return arr


def _threads(b: int, n: int, m: int) -> int:
    return max(1, min(torch.get_num_threads(), b * n * (n + m + 1) // _PAIRS_PER_THREAD))


def _suffix(dtype: torch.dtype) -> str:
    return "_f32" if dtype == torch.float32 else "_f64"


def forward(p, x, s, h, c_att, c_def, e_att, e_def):
    """(force (B, N, 3), log_att (B, N), log_def (B, M), log_hvu (B,)): as :func:`swarm_env.sim.kernels.torch_pairs.forward`.

    Inputs: CPU tensors of one dtype (float32 or float64); made contiguous here. No autograd.
    """
    return _forward(p, [t.detach().contiguous() for t in (x, s, h, c_att, c_def, e_att, e_def)])


def _forward(p, ins):
    """:func:`forward` on inputs already detached and contiguous."""
    lib = _load()
    x, s = ins[0], ins[1]
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    force = x.new_empty((b, n, 3))
    log_att, log_def, log_hvu = x.new_empty((b, n)), x.new_empty((b, m)), x.new_empty((b,))
    fn = getattr(lib, "pairs_forward" + _suffix(x.dtype))
    rc = fn(_params(p, x.dtype), b, n, m, *(t.data_ptr() for t in ins),
            force.data_ptr(), log_att.data_ptr(), log_def.data_ptr(), log_hvu.data_ptr(), _threads(b, n, m))
    if rc:
        raise MemoryError("native pair kernel: out of memory for its work space")
    return force, log_att, log_def, log_hvu


def backward(p, ins, g_force, g_log_att, g_log_def, g_log_hvu):
    """The vector-Jacobian product of :func:`forward` at the (contiguous) inputs ``ins``: the seven
    gradients (x, s, h, c_att, c_def, e_att, e_def); a None output gradient counts as zero."""
    lib = _load()
    x, s = ins[0], ins[1]
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    zero = lambda shape, g: x.new_zeros(shape) if g is None else g.to(x.dtype).contiguous()  # noqa: E731
    gs_in = [zero((b, n, 3), g_force), zero((b, n), g_log_att), zero((b, m), g_log_def), zero((b,), g_log_hvu)]
    outs = [torch.empty_like(t) for t in ins]
    fn = getattr(lib, "pairs_backward" + _suffix(x.dtype))
    rc = fn(_params(p, x.dtype), b, n, m, *(t.data_ptr() for t in ins), *(g.data_ptr() for g in gs_in),
            *(o.data_ptr() for o in outs), _threads(b, n, m))
    if rc:
        raise MemoryError("native pair kernel: out of memory for its work space")
    return outs


class PairKernel(torch.autograd.Function):
    """:func:`forward` with :func:`backward` as its gradient (first order: ``create_graph`` is refused)."""

    @staticmethod
    def forward(ctx, p, x, s, h, c_att, c_def, e_att, e_def):
        ins = [t.detach().contiguous() for t in (x, s, h, c_att, c_def, e_att, e_def)]
        ctx.p = p
        ctx.save_for_backward(*ins)
        return _forward(p, ins)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_force, g_log_att, g_log_def, g_log_hvu):
        grads = backward(ctx.p, ctx.saved_tensors, g_force, g_log_att, g_log_def, g_log_hvu)
        return (None, *(g if need else None for g, need in zip(grads, ctx.needs_input_grad[1:])))
