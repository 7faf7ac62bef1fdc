"""The fused all-pairs kernel in C (forward and backward), built at first use, loaded with ctypes.

The torch kernel (:mod:`swarm_env.sim.kernels.torch_pairs`) makes about a dozen passes over the
(B, N, N + M) pair arrays per evaluation and its backward as many again: on a CPU it is bound by
memory traffic and by the ~100 operator calls per chunk, not by arithmetic (docs/performance.md).
``_pairs.c`` visits every pair once, in registers: the difference vector, 1/r, the pair weight, the
force, both damage kernels and their log-factors in one loop that the compiler vectorises (AVX2 on
x86-64), and the backward recomputes what it needs in a second such loop instead of saving pair
arrays. Engagements are split over torch's OpenMP threads.

It is plain C (no Python or torch headers), compiled here with the system C compiler (about 3 s;
the fused step of :mod:`.native_step`, 15-20 s: callers wait for it, unless
:func:`build_in_background` is on, as in a process with an environment) and cached in ``$SWARM_NATIVE_CACHE`` or ``$XDG_CACHE_HOME/swarm_env/native``
(``~/.cache/...``), keyed by the source, the compiler, its flags and the CPU's feature flags (the
build uses ``-march=native``; a home shared between different machines gets one build per CPU
type). The file is written under a temporary name and renamed, so concurrent first uses are safe.

A library is loaded only under the project's one trust rule (:mod:`swarm_env.files`): a regular
file of this user's that nobody else can write, in a folder of the same kind, whose SHA-256 is the
one recorded at its build; the file that is loaded is the open file that was checked. A cache folder
that breaks the rule is not used, and a library that does (planted, damaged, a link) is removed and
built again; see :func:`build`.

Every entry point checks its arguments (shape, dtype, device, batch; :func:`check_inputs`) before
any C call: the C code trusts them.

:func:`available` says whether it is in use; without a C compiler, where the build fails, or with
``SWARM_NO_NATIVE=1``, the torch kernel runs instead (the same results to float rounding; the test
suite checks the two against each other and against the float64 reference) and :func:`status` says
why. Nothing here is ever needed for correctness.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from importlib import resources
from pathlib import Path

import torch

from ...files import TrustedFile, make_private_dir, open_trusted, sha256_file
from ..model import ERFC_CAP

__all__ = ["PairKernel", "available", "backward", "build", "build_in_background", "cache_dir", "check_inputs", "constants", "find_built", "forward", "library_name",
           "load_verified", "open_verified", "refused", "status"]

log = logging.getLogger("swarm_env")

_SOURCES = ("_pairs.c", "_pairs_impl.h")
# every library built here: its name prefix -> its sources (the first is compiled, it includes the
# others); the fused step (:mod:`.native_step`) includes the pair kernel
LIBRARIES = {"pairs": _SOURCES, "step": ("_step.c", "_step_impl.h", *_SOURCES)}
_ABI = 1
_COMPILE_FLAGS = ["-O3", "-std=c99", "-fPIC", "-pthread", "-fno-math-errno", "-fno-trapping-math",
                  "-funsafe-math-optimizations", "-ffinite-math-only", "-ffp-contract=fast"]
# -ffinite-math-only lets 1/sqrt and 1/x be the vector estimates plus a Newton step; the kernel checks
# each engagement's inputs for NaN and infinity itself (on the bit patterns) and returns NaN for it.
# The compile and link steps are separate and the link has none of these flags: linking with
# -ffast-math can add crtfastmath.o, which turns on flush-to-zero for the whole process.
# The fused step keeps IEEE semantics for inf and NaN (no -ffinite-math-only): its log-space hazards
# clamp values that can be -inf or NaN in float32 (an attacker's pair value with every defender
# destroyed in P2) with selects such as `v > LOG_ZERO ? v : LOG_ZERO`; under -ffinite-math-only the
# compiler may turn those into max instructions that pass a NaN through, and a whole float32 gradient
# came out NaN (paper_100v25, sigma_a 2.45, all 25 defenders lost; tests/swarm_env/sim/test_native_step.py).
# It costs the step about 5 % (paper_100v25 objective gradient, order 15).
_DROP_FLAGS = {"step": ("-ffinite-math-only",)}


def _compile_flags(prefix: str) -> list[str]:
    return [f for f in _COMPILE_FLAGS if f not in _DROP_FLAGS.get(prefix, ())]


_LINK_FLAGS = ["-shared", "-pthread"]
_ARCH_FLAGS = ["-march=native", "-mrecip"]
# below this many pair evaluations per thread (B N (N + M)) the thread start costs more than it saves
_PAIRS_PER_THREAD = 150_000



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


def _run(cmd: list[str], cwd: str | None = None) -> tuple[bool, str]:
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=cwd)
    except (OSError, subprocess.SubprocessError) as e:
        return False, str(e)
    return done.returncode == 0, (done.stderr or done.stdout).strip()


def library_name(prefix: str = "pairs") -> str:
    """The file name of this build of library ``prefix`` (:data:`LIBRARIES`): ``<prefix>-<key>.so``, the
    key hashing the sources, the compiler and its version, the flags, the CPU's feature flags, the ABI
    and the platform."""
    cc = _compiler()
    _, version = _run([cc, "--version"]) if cc else (False, "")
    key = hashlib.sha256()
    for part in (*_sources(prefix).values(), (cc or "").encode(), version.encode(),
                 repr((_compile_flags(prefix), _LINK_FLAGS, _variants())).encode(), _cpu_signature().encode(), str(_ABI).encode(),
                 platform.platform().encode()):
        key.update(part)
        key.update(b"\0")
    return f"{prefix}-{key.hexdigest()[:20]}{'.dll' if os.name == 'nt' else '.so'}"


def _sources(prefix: str = "pairs") -> dict[str, bytes]:
    if prefix not in LIBRARIES:
        raise ValueError(f"unknown native library {prefix!r}; one of {sorted(LIBRARIES)}")
    pkg = resources.files(__package__)
    return {name: pkg.joinpath(name).read_bytes() for name in LIBRARIES[prefix]}


def _digest_path(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def open_verified(lib: Path) -> TrustedFile | None:
    """The library ``lib`` opened for loading if it passes the trust rule
    (:func:`swarm_env.files.open_trusted`: a regular file of this user's, writable by nobody else, in
    a folder of the same kind) and its content is the one recorded at its build (its SHA-256 beside
    it, in a trusted file too); None otherwise: a damaged, planted or linked file is never loaded."""
    lib_file = open_trusted(lib)
    if lib_file is None:
        return None
    digest = open_trusted(_digest_path(lib))
    try:
        want = os.read(digest.fd, 128).decode("ascii", "replace").strip() if digest is not None else ""
        if want and lib_file.sha256() == want:
            return lib_file
    finally:
        if digest is not None:
            digest.close()
    lib_file.close()
    return None


def _candidate_dirs() -> list[Path]:
    """The cache folder, then this user's folder under the temp directory."""
    return [cache_dir(), Path(tempfile.gettempdir()) / f"swarm_env-native-{_user()}"]


def _discard(path: Path) -> None:
    """Remove a library (or its digest) that failed the checks: a link, a file another user may have
    written, or a damaged one. It is rebuilt, never loaded."""
    for p in (path, _digest_path(path)):
        with contextlib.suppress(FileNotFoundError, IsADirectoryError, PermissionError):
            p.unlink()


def find_built(prefix: str = "pairs") -> Path | None:
    """The verified build of library ``prefix`` in one of the cache folders, or None (nothing is built)."""
    if _compiler() is None:
        return None
    name = library_name(prefix)
    for folder in _candidate_dirs():  # the folder build() would use: the first usable one
        try:
            make_private_dir(folder)
        except PermissionError:
            continue
        found = open_verified(folder / name)
        if found is None:
            return None
        found.close()
        return folder / name
    return None


def build(prefix: str = "pairs") -> Path:
    """Compile library ``prefix`` (:data:`LIBRARIES`: the pair kernel, or the fused step of
    :mod:`.native_step`) into a private cache folder (a no-op when a verified build is there) and
    return its path.

    The folder is ``$SWARM_NATIVE_CACHE`` or ``~/.cache/swarm_env/native`` if it is a private folder
    of this user's (created with mode 0700), else ``$TMPDIR/swarm_env-native-<uid>`` under the same
    rule (refused when another user created it), else a fresh private folder of this process. A
    library found there is used only if :func:`open_verified` accepts it; one that does not (damaged,
    planted, a link) is removed and built again. The file and its digest are written under temporary
    names and renamed, so concurrent first uses are safe and a failed build leaves nothing behind.

    Raises:
        RuntimeError: no C compiler, or the compiler failed (its message included), or no folder
            could hold the library.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (looked for $CC, cc, gcc, clang)")
    name = library_name(prefix)
    why = []
    for folder in _candidate_dirs():
        try:
            make_private_dir(folder)
        except PermissionError as exc:
            why.append(str(exc))
            log.info("swarm_env: %s; trying the next folder for the native kernel", exc)
            continue
        lib = folder / name
        found = open_verified(lib)
        if found is not None:
            found.close()
            return lib
        _discard(lib)
        try:
            _compile(cc, lib, prefix)
        except OSError as exc:  # a full disk, a read-only folder: the next folder
            why.append(f"{folder}: {exc}")
            continue
        return lib
    folder = Path(tempfile.mkdtemp(prefix=f"swarm_env-native-{_user()}-"))  # private (0700), new, this process's
    lib = folder / name
    try:
        _compile(cc, lib, prefix)
    except OSError as exc:
        shutil.rmtree(folder, ignore_errors=True)
        raise RuntimeError(f"no folder could hold the native kernel ({'; '.join([*why, str(exc)])})") from None
    return lib


def _compile(cc: str, lib: Path, prefix: str = "pairs") -> None:
    """Build the library into ``lib`` (and its digest beside it), atomically; raises RuntimeError when
    the compiler fails, OSError when the folder cannot take the files (nothing is left behind)."""
    with tempfile.TemporaryDirectory(prefix="swarm-native-") as tmp:
        sources = _sources(prefix)
        for fname, data in sources.items():
            Path(tmp, fname).write_bytes(data)
        msg = ""
        for arch, omp in _variants():  # the fastest build this compiler makes
            # relative names in a fixed layout: the same inputs give the same bytes (concurrent builds agree)
            ok, msg = _run([cc, *_compile_flags(prefix), *arch, *omp, "-c", next(iter(sources)), "-o", f"{prefix}.o"], cwd=tmp)
            if ok:
                ok, msg = _run([cc, *_LINK_FLAGS, *omp, f"{prefix}.o", "-o", f"{prefix}.so", "-lm"], cwd=tmp)
            if ok:
                break
        else:
            raise RuntimeError(f"{cc} failed to build the native kernel: {msg[-2000:]}")
        so = Path(tmp, f"{prefix}.so")
        _install(so.read_bytes(), _digest_path(lib), text=True, digest=sha256_file(so))
        _install(so.read_bytes(), lib)


def _install(data: bytes, dest: Path, text: bool = False, digest: str = "") -> None:
    """Write ``data`` (or, with ``text``, the ``digest``) to ``dest`` via a private temporary file and a rename."""
    fd, part = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name.split('-')[0]}-", suffix=".part")
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(digest.encode() + b"\n" if text else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(part, dest)  # atomic: a concurrent first use sees either nothing or the whole file
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(part)
        raise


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


class NativeLibrary:
    """One native library of this package: built on first use (:func:`build` of ``prefix``), loaded
    under the trust rule (:func:`load_verified`), its ABI version checked and its functions declared
    (``declare(lib)``); where any of it fails, ``None`` with the reason (one warning naming what runs
    instead). The pair kernel and the fused step each have one."""

    def __init__(self, prefix: str, what: str, fallback: str, abi_symbol: str, abi: int, declare) -> None:
        self.prefix, self.what, self.fallback = prefix, what, fallback
        self.abi_symbol, self.abi, self.declare = abi_symbol, abi, declare
        self._lock = threading.Lock()
        self.lib: ctypes.CDLL | None = None
        self.tried, self.reason = False, "not built yet"
        self._builder: _BackgroundBuild | None = None

    def load(self) -> ctypes.CDLL | None:
        with self._lock:
            if self.tried:
                return self.lib
            if os.environ.get("SWARM_NO_NATIVE"):
                self.tried, self.reason = True, "disabled by SWARM_NO_NATIVE"
                return None
            built: Path | BaseException | None = None
            if _POLICY["background"]:
                b = self._builder
                if b is None or b.owner != os.getpid():  # none yet (or a forked child's copy: its own)
                    built = find_built(self.prefix)
                    if built is None:
                        self._builder = _BackgroundBuild(self.prefix, self.what)
                        self.reason = "being built in the background"
                        return None
                elif b.running():
                    return None
                else:
                    built = b.result()
            self.tried = True
            try:
                if isinstance(built, BaseException):
                    raise built
                lib = load_verified(built if built is not None else build(self.prefix))
                if getattr(lib, self.abi_symbol)() != self.abi:
                    raise RuntimeError("the cached library has another ABI version")
                self.declare(lib)
            except (OSError, RuntimeError, AttributeError) as e:
                self.reason = f"unavailable: {e}"
                log.warning("swarm_env: the %s is unavailable (%s); using the %s (same results, slower). "
                            "Set SWARM_NO_NATIVE=1 to skip the build.", self.what, e, self.fallback)
                return None
            self.lib, self.reason = lib, "in use"
            return lib

    def get(self) -> ctypes.CDLL:
        """The loaded library, or a RuntimeError with the reason it is not there."""
        lib = self.load()
        if lib is None:
            raise RuntimeError(f"the {self.what} is not available ({self.reason})")
        return lib

    def available(self) -> bool:
        """Whether the library is built and loaded (builds it on the first call)."""
        return self.load() is not None

    def status(self) -> str:
        """Why the library is or is not in use ("in use", "disabled by ...", "unavailable: ...")."""
        self.load()
        return self.reason

    def reset(self) -> None:
        """Forget the loaded library (tests; the next call loads or builds it again)."""
        with self._lock:
            self.lib, self.tried, self.reason, self._builder = None, False, "not built yet", None

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for this process's background build of the library (if one is running); True when none
        is left running after ``timeout`` seconds."""
        b = self._builder
        if b is not None and b.owner == os.getpid():
            try:
                b.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                return False
        return True


# how a library that is not in the cache yet is built at its first use: in the caller's thread (the
# default: the caller waits, a few seconds for the pair kernel, 15-20 s for the fused step at -O3, which
# runs 2.5-3x faster than at -O2), or in a background process while the callers run the torch code
# (the environments' choice, so that their first step never waits: build_in_background)
_POLICY = {"background": False}


def build_in_background(enabled: bool = True) -> bool:
    """Build native libraries that are not in the cache yet in a background process (True), the callers running the torch kernel and step meanwhile and switching to the native ones
    at the first call after the build (the same results to float rounding), or in the caller's thread
    at the first use (False, the default). The environments turn it on (unless ``SWARM_COMPILE_WAIT=1``),
    so that their first step never waits for a C compiler; returns the previous setting."""
    old, _POLICY["background"] = _POLICY["background"], bool(enabled)
    return old


class _BackgroundBuild:
    """One library's build in a detached builder process (like the compiled decisions' packages): it
    finishes and caches the library even when this process exits first, and leaves nothing behind
    (the build writes under temporary names and renames, :func:`build`)."""

    # niced (the stepping process first), less than the compiled decisions' builder (10): this build is
    # seconds, and the native step speeds up every decision until that package is there
    _CODE = ("import contextlib, os, sys\nwith contextlib.suppress(OSError, AttributeError): os.nice(5)\n"
             "from swarm_env.sim.kernels.native import build; build(sys.argv[1])")

    def __init__(self, prefix: str, what: str) -> None:
        self.owner, self.prefix = os.getpid(), prefix
        root = str(Path(__file__).resolve().parents[3])  # the folder holding this swarm_env
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])}
        env.pop("SWARM_NO_NATIVE", None)
        self.proc = subprocess.Popen([sys.executable, "-c", self._CODE, prefix], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                                     start_new_session=True)
        log.info("swarm_env: building the %s in the background (process %d; once per machine; the torch code "
                 "runs meanwhile)", what, self.proc.pid)

    def running(self) -> bool:
        return self.proc.poll() is None

    def result(self) -> Path | BaseException:
        """The built library's path, or the error that stopped the build (after it ended)."""
        _, err = self.proc.communicate()
        found = find_built(self.prefix) if self.proc.returncode == 0 else None
        if found is not None:
            return found
        lines = [ln for ln in err.decode(errors="replace").splitlines() if ln.strip()]
        return RuntimeError(lines[-1][:2000] if lines else f"the builder exited with status {self.proc.returncode}")


def _declare_pairs(lib: ctypes.CDLL) -> None:
    for suf in ("_f32", "_f64"):
        getattr(lib, "pairs_forward" + suf).argtypes = [_P, _I64, _I64, _I64, *[_P] * 11, ctypes.c_int]
        getattr(lib, "pairs_backward" + suf).argtypes = [_P, _I64, _I64, _I64, *[_P] * 18, ctypes.c_int]
        getattr(lib, "pairs_forward" + suf).restype = ctypes.c_int
        getattr(lib, "pairs_backward" + suf).restype = ctypes.c_int


# the verified files of the loaded libraries stay open: dlopen knows a library by the name it was
# opened with (/proc/self/fd/N), and a second library opened through a reused N would be taken for
# the first one (the step library for the pair kernel's)
_OPEN_FILES: list[TrustedFile] = []


def load_verified(path: Path) -> ctypes.CDLL:
    """The library ``path`` loaded through the very file :func:`open_verified` checked (its fd kept
    open while the process runs, so that its name is never another library's); RuntimeError if it
    does not pass the checks."""
    checked = open_verified(path) or refused(path)
    try:
        lib = ctypes.CDLL(checked.path)  # exactly the file that was checked
    except BaseException:
        checked.close()
        raise
    _OPEN_FILES.append(checked)
    return lib


def refused(path: Path):
    """Raise the error of a library that does not pass :func:`open_verified` (for ``with ... or refused(p)``)."""
    raise RuntimeError(f"{path} does not pass the checks for a library to load")


_PAIRS = NativeLibrary("pairs", "native pair kernel", "torch kernel", "swarm_pairs_abi", _ABI, _declare_pairs)
_load, _library, available, status, _reset = _PAIRS.load, _PAIRS.get, _PAIRS.available, _PAIRS.status, _PAIRS.reset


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


def constants(p, dtype: torch.dtype):
    """The kernel's constants as the C double array its entry points take (the fused step's start with them)."""
    return _params(p, dtype)


def _threads(b: int, n: int, m: int) -> int:
    return max(1, min(torch.get_num_threads(), b * n * (n + m + 1) // _PAIRS_PER_THREAD))


def _suffix(dtype: torch.dtype) -> str:
    return "_f32" if dtype == torch.float32 else "_f64"


_INPUTS = ("x", "s", "h", "c_att", "c_def", "e_att", "e_def")
_GRADS = ("g_force", "g_log_att", "g_log_def", "g_log_hvu")


def check_inputs(x, s, h, c_att, c_def, e_att, e_def) -> tuple[int, int, int]:
    """(B, N, M) of the kernel's inputs, after checking every argument (the C code trusts them).

    Raises:
        TypeError: an argument that is not a tensor.
        ValueError: naming the argument: not on the CPU (meta tensors included), not float32 or
            float64, a dtype other than ``x``'s, or a shape other than x (B, N, 3), s (B, M, 3),
            h (B, 3), c_att and e_att (B, N), c_def and e_def (B, M).
    """
    args = dict(zip(_INPUTS, (x, s, h, c_att, c_def, e_att, e_def)))
    for name, t in args.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"native kernel: {name} must be a tensor, got {type(t).__name__}")
        if t.device.type != "cpu":
            raise ValueError(f"native kernel: {name} is on {t.device}; the native kernel runs on the CPU")
        if t.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"native kernel: {name} has dtype {t.dtype}; expected float32 or float64")
        if t.dtype != x.dtype:
            raise ValueError(f"native kernel: {name} has dtype {t.dtype}, x has {x.dtype}: give every input one dtype")
    if x.dim() != 3 or x.shape[2] != 3:
        raise ValueError(f"native kernel: x must have shape (B, N, 3), got {tuple(x.shape)}")
    b, n = x.shape[0], x.shape[1]
    m = s.shape[1] if s.dim() == 3 else -1
    want = {"s": (b, m, 3), "h": (b, 3), "c_att": (b, n), "c_def": (b, m), "e_att": (b, n), "e_def": (b, m)}
    for name, shape in want.items():
        if tuple(args[name].shape) != shape or m < 0:
            raise ValueError(f"native kernel: {name} must have shape {shape if m >= 0 else '(B, M, 3)'} "
                             f"(x is {tuple(x.shape)}), got {tuple(args[name].shape)}")
    return b, n, m


def _check_grads(b: int, n: int, m: int, dtype: torch.dtype, grads) -> None:
    for name, g, shape in zip(_GRADS, grads, ((b, n, 3), (b, n), (b, m), (b,))):
        if g is None:
            continue
        if not isinstance(g, torch.Tensor) or g.device.type != "cpu" or tuple(g.shape) != shape:
            raise ValueError(f"native kernel: the output gradient {name} must be a CPU tensor of shape {shape}, got "
                             f"{getattr(g, 'device', type(g).__name__)} {tuple(getattr(g, 'shape', ()))}")
        if not g.is_floating_point():
            raise ValueError(f"native kernel: the output gradient {name} has dtype {g.dtype}; expected {dtype}")


def forward(p, x, s, h, c_att, c_def, e_att, e_def):
    """(force (B, N, 3), log_att (B, N), log_def (B, M), log_hvu (B,)): as :func:`swarm_env.sim.kernels.torch_pairs.forward`.

    Inputs: CPU tensors of one dtype (float32 or float64) of the shapes :func:`check_inputs` names
    (any strides: they are made contiguous here). No autograd.
    """
    check_inputs(x, s, h, c_att, c_def, e_att, e_def)
    return _forward(p, [t.detach().contiguous() for t in (x, s, h, c_att, c_def, e_att, e_def)])


def _forward(p, ins):
    """:func:`forward` on inputs already checked, detached and contiguous."""
    x, s = ins[0], ins[1]
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    force = x.new_empty((b, n, 3))
    log_att, log_def, log_hvu = x.new_empty((b, n)), x.new_empty((b, m)), x.new_empty((b,))
    if b == 0 or n == 0:  # nothing to evaluate (and nothing for the C code to read)
        return force, log_att, log_def.zero_(), log_hvu.zero_()
    lib = _library()
    fn = getattr(lib, "pairs_forward" + _suffix(x.dtype))
    rc = fn(_params(p, x.dtype), b, n, m, *(t.data_ptr() for t in ins),
            force.data_ptr(), log_att.data_ptr(), log_def.data_ptr(), log_hvu.data_ptr(), _threads(b, n, m))
    if rc:
        raise MemoryError("native pair kernel: out of memory for its work space")
    return force, log_att, log_def, log_hvu


def backward(p, ins, g_force, g_log_att, g_log_def, g_log_hvu):
    """The vector-Jacobian product of :func:`forward` at the inputs ``ins``: the seven gradients
    (x, s, h, c_att, c_def, e_att, e_def); a None output gradient counts as zero."""
    b, n, m = check_inputs(*ins)
    grads = (g_force, g_log_att, g_log_def, g_log_hvu)
    _check_grads(b, n, m, ins[0].dtype, grads)
    ins = [t.detach().contiguous() for t in ins]
    x = ins[0]
    if b == 0 or n == 0:
        return [torch.zeros_like(t) for t in ins]
    lib = _library()
    zero = lambda shape, g: x.new_zeros(shape) if g is None else g.detach().to(x.dtype).contiguous()  # noqa: E731
    gs_in = [zero(shape, g) for shape, g in zip(((b, n, 3), (b, n), (b, m), (b,)), grads)]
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
        check_inputs(x, s, h, c_att, c_def, e_att, e_def)
        ins = [t.detach().contiguous() for t in (x, s, h, c_att, c_def, e_att, e_def)]
        ctx.p = p
        ctx.save_for_backward(*ins)
        return _forward(p, ins)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_force, g_log_att, g_log_def, g_log_hvu):
        grads = backward(ctx.p, ctx.saved_tensors, g_force, g_log_att, g_log_def, g_log_hvu)
        return (None, *(g if need else None for g, need in zip(grads, ctx.needs_input_grad[1:])))
