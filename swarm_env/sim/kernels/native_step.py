"""The fused native physics step: n steps of B engagements in one C call, forward and backward.

:func:`swarm_env.sim.physics.advance` is the model's step in about 40 torch operations (mode rules,
velocity Verlet with the cached evaluation, attrition, P0 removals) around one call of the pair
kernel, and the optimisers' log-space hazards (:func:`swarm_env.sim.kernels.hazards.log_hazards`)
are as many again; at the batch sizes of the model-based loops (B = 1 for ``swarm optimize``, tens
for MPC) the per-operation overhead and autograd's tape of every operation of every step dominate.
``_step.c`` runs the same step, ``n`` times, in C:

* one call advances B engagements by n steps, each engagement in one thread from start to end
  (OpenMP on torch's threads, as the pair kernel; engagements never synchronise);
* defenders under held accelerations ``u`` (B, M, 3), per-step accelerations (n, B, M, 3), or on
  prescribed positions s_{k+1} (n, B, M, 3) with optional velocities;
* P0 removals from uniforms computed here with :mod:`swarm_env.sim.rng` for the n steps (the same
  counters as the torch step: the same draws bit for bit);
* optionally the log-space hazards of every step (as ``Simulator.rollout(log_hazard=True)``);
* the pairwise evaluation is the pair kernel's own code (``_step.c`` includes ``_pairs.c``), so
  forces and log-factors are :mod:`.native`'s to the last bit.

Its gradient is a reverse sweep in C over the n steps (:class:`_Steps`, a
``torch.autograd.Function``): the forward keeps a tape of the states at t_0 .. t_n (12 N + 9 M + 4
numbers per step and engagement: memory linear in the steps with a small constant, no autograd node
per operation), and the backward recomputes inside each step and calls the pair kernel's backward.
A whole open-loop rollout is one forward call and one backward call. Above ``TAPE_BUDGET_BYTES`` the
tape keeps only every K-th state and the backward re-runs each segment of K steps from it
(checkpointing: one more forward, memory cut K-fold).

Why one native call per n steps with its own backward, and not the pair kernel as a torch custom
operator inside a compiled step: the loops this serves (the optimiser's objective, MPC's
re-planning, APG) run eagerly, differentiate through hundreds of steps at B = 1 .. 100, and need the
backward; a custom operator would still leave ~40 torch operations per step and one autograd node
each (or a ``torch.compile`` graph per horizon length and batch, recompiled for every new shape, with
inductor's slower erfc), while here a rollout of 1,200 steps is one forward and one backward call.

The torch step stays the reference and the fallback: :func:`usable` says when a simulator takes this
path (CPU, float32 / float64, the all-pairs interaction without ``compile_kernel``, the native pair
kernel in use, not inside a compiled caller); ``SWARM_NO_NATIVE=1``, ``SWARM_NO_NATIVE_STEP=1``,
:func:`swarm_env.sim.kernels.use_native_kernel` (False) or :func:`use_native_step` (False) switch it
off. The library is built and loaded under the pair kernel's one build and trust rule
(:func:`.native.build` with ``prefix="step"``, :func:`.native.open_verified`), and every entry point
checks its arguments (:func:`check_step_inputs`, :func:`check_tape_inputs`) before any C call.
"""

from __future__ import annotations

import ctypes
import math
import os
from dataclasses import dataclass

import torch

from .. import rng
from ..model import Params
from . import native
from .shared import Evaluation

__all__ = ["Extras", "advance", "available", "check_step_inputs", "check_tape_inputs", "log_hazards", "status",
           "usable", "use_native_step"]

_ABI = 1
_MODES = {"P0": 0, "P1": 1, "P2": 2, "P3": 3}
# the tape of a gradient rollout above this many bytes keeps every K-th state only (checkpointing)
TAPE_BUDGET_BYTES = 512 << 20
# P0 draws of a rollout without gradient are computed for segments of at most this many numbers
DRAWS_BUDGET = 4 << 20
# below this many pair evaluations per thread (B n N (N + M)) the thread start costs more than it saves
_PAIRS_PER_THREAD = 150_000

# SWARM_NO_NATIVE_STEP=1: the torch step around the native pair kernel (A/B runs of whole commands)
_ENABLED = {"on": not os.environ.get("SWARM_NO_NATIVE_STEP")}


def _declare(lib: ctypes.CDLL) -> None:
    for suf in ("_f32", "_f64"):
        for name in ("steps_forward", "steps_backward"):
            fn = getattr(lib, name + suf)
            fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            fn.restype = ctypes.c_int
        fn = getattr(lib, "hazards" + suf)
        fn.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, *[ctypes.c_void_p] * 8]
        fn.restype = ctypes.c_int


_STEP = native.NativeLibrary("step", "native step", "torch step", "swarm_step_abi", _ABI, _declare)
_load, _library, available, status, _reset = _STEP.load, _STEP.get, _STEP.available, _STEP.status, _STEP.reset


def use_native_step(enabled: bool) -> bool:
    """Let simulators take the native step where it is usable (True, the default) or never (the
    torch step, with the native pair kernel where that is in use); returns the previous setting."""
    old, _ENABLED["on"] = _ENABLED["on"], bool(enabled)
    return old


def usable(p: Params, mode: str, dtype: torch.dtype, device: torch.device, *, interaction: str = "all_pairs",
           compile_kernel: bool = False, log_hazard: bool = False) -> bool:
    """Whether a simulation of these settings steps through the native step (see the module docstring)."""
    if not _ENABLED["on"] or torch.compiler.is_compiling():
        return False
    if torch.device(device).type != "cpu" or dtype not in (torch.float32, torch.float64):
        return False
    if interaction != "all_pairs" or compile_kernel or mode not in _MODES:
        return False
    if log_hazard and not (p.lambda_a > 0 and p.lambda_d > 0):
        return False
    from . import native_kernel_active  # the pair kernel's switch (kernels/__init__ imports this module)

    return native_kernel_active(torch.empty(0, dtype=dtype)) and available()


_PRM_CACHE: dict = {}


def _prm(p: Params, mode: str, dtype: torch.dtype):
    """The step's constants as a C double array: the pair kernel's, then the integrator's and the
    hazards' (see load_sprm in _step_impl.h)."""
    key = (p, mode, dtype)
    arr = _PRM_CACHE.get(key)
    if arr is None:
        la_dt, ld_dt = p.lambda_a * p.dt, p.lambda_d * p.dt
        vals = [*native.constants(p, dtype), p.dt, p.damping, p.a_max, p.u_max,
                -1.0 if p.v_max is None else p.v_max, p.threshold,
                math.log(la_dt) if la_dt > 0 else -1e30, math.log(ld_dt) if ld_dt > 0 else -1e30,
                1.0 if la_dt <= 0.01 else 0.0, 1.0 if ld_dt <= 0.01 else 0.0, float(_MODES[mode])]
        arr = _PRM_CACHE[key] = (ctypes.c_double * len(vals))(*vals)
    return arr


@dataclass(frozen=True)
class _Cfg:
    p: Params
    mode: str
    n: int  # steps
    kind: int  # 0: u held, 1: u per step, 2: prescribed positions
    has_w: bool
    log_hazard: bool
    record: bool


def _suffix(dtype: torch.dtype) -> str:
    return "_f32" if dtype == torch.float32 else "_f64"


def _tape_size(n_att: int, n_def: int) -> int:
    return 12 * n_att + 9 * n_def + 4


def _threads(b: int, steps: int, n: int, m: int) -> int:
    return max(1, min(torch.get_num_threads(), b, b * steps * n * (n + m + 1) // _PAIRS_PER_THREAD))


def _ptr(t: torch.Tensor | None) -> int:
    return 0 if t is None or t.numel() == 0 else t.data_ptr()


# -- argument checks (the C code trusts its pointers: every argument is checked before a call) ----
_IN_NAMES = ("attacker_pos", "attacker_vel", "attacker_q", "defender_pos", "defender_vel", "defender_q", "hvu_q",
             "hvu_log_q", "hvu_pos", "force", "log_att", "log_def", "log_hvu", "attacker_alive", "defender_alive",
             "hvu_alive", "control", "defender_vel sequence", "P0 draws")
_GRAD_NAMES = ("attacker_pos", "attacker_vel", "attacker_q", "defender_pos", "defender_vel", "defender_q", "hvu_q",
               "hvu_log_q", "force", "log_att", "log_def", "log_hvu", "hvu_q history", "attacker_q history",
               "defender_q history", "hvu_log_q history", "attacker_pos record", "defender_pos record",
               "hvu_log_hazard", "attacker_log_hazard")


def _check(name: str, t, shape: tuple[int, ...] | None, dtype: torch.dtype, what: str) -> None:
    """One argument: a contiguous CPU tensor of ``dtype`` and ``shape`` (None: absent, no elements)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"native step: {name} must be a tensor, got {type(t).__name__}")
    if t.device.type != "cpu":
        raise ValueError(f"native step: {name} is on {t.device}; the native step runs on the CPU")
    if t.dtype != dtype:
        raise ValueError(f"native step: {name} has dtype {t.dtype}; expected {dtype} ({what})")
    if shape is None:
        if t.numel():
            raise ValueError(f"native step: {name} must be empty here, got shape {tuple(t.shape)}")
        return
    if tuple(t.shape) != shape:
        raise ValueError(f"native step: {name} must have shape {shape} ({what}), got {tuple(t.shape)}")
    if not t.is_contiguous():
        raise ValueError(f"native step: {name} must be contiguous (call .contiguous() on it)")


def _ctrl_shape(cfg: _Cfg, b: int, m: int) -> tuple[int, ...]:
    return (b, m, 3) if cfg.kind == 0 else (cfg.n, b, m, 3)


def check_step_inputs(cfg: _Cfg, ins: list) -> tuple[int, int, int]:
    """(B, N, M) of the forward's 19 inputs (x v qa s w qd q0 lq0 h F la ld lh aa ad ah ctrl w_seq
    draws), after checking the shape, dtype, device, contiguity and batch of every one of them.

    Raises:
        TypeError: an argument that is not a tensor.
        ValueError: naming the argument and what it must be.
    """
    if len(ins) != 19:
        raise ValueError(f"native step: expected 19 inputs, got {len(ins)}")
    if cfg.kind not in (0, 1, 2) or cfg.n < 1 or cfg.mode not in _MODES:
        raise ValueError(f"native step: bad configuration (kind {cfg.kind}, n {cfg.n}, mode {cfg.mode!r})")
    x = ins[0]
    if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[2] != 3:
        raise ValueError(f"native step: attacker_pos must have shape (B, N, 3), got {tuple(getattr(x, 'shape', ()))}")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"native step: attacker_pos has dtype {x.dtype}; expected float32 or float64")
    s = ins[3]
    if not isinstance(s, torch.Tensor) or s.dim() != 3 or s.shape[2] != 3 or s.shape[0] != x.shape[0]:
        raise ValueError(f"native step: defender_pos must have shape (B, M, 3) with B = {x.shape[0]}, got "
                         f"{tuple(getattr(s, 'shape', ()))}")
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    dt, bo = x.dtype, torch.bool
    what = f"B = {b}, N = {n}, M = {m}, {cfg.n} steps"
    shapes = ((b, n, 3), (b, n, 3), (b, n), (b, m, 3), (b, m, 3), (b, m), (b,), (b,), (b, 3), (b, n, 3), (b, n),
              (b, m), (b,), (b, n), (b, m), (b,), _ctrl_shape(cfg, b, m),
              (cfg.n, b, m, 3) if cfg.has_w else None, (cfg.n, b, 1 + n + m) if cfg.mode == "P0" else None)
    dtypes = (dt,) * 13 + (bo,) * 3 + (dt,) * 3
    for name, t, shape, dty in zip(_IN_NAMES, ins, shapes, dtypes):
        _check(name, t, shape, dty, what)
    return b, n, m


def check_tape_inputs(cfg: _Cfg, tape: torch.Tensor, h: torch.Tensor, ctrl: torch.Tensor, grads: list,
                      n_att: int) -> tuple[int, int, int]:
    """(B, N, M) of the backward's inputs (the tape of every state, the HVU, the control and the 20
    output gradients, None for zero), after checking every one of them.

    Raises:
        TypeError / ValueError: as :func:`check_step_inputs`.
    """
    if not isinstance(tape, torch.Tensor) or tape.dim() != 3:
        raise ValueError(f"native step: the tape must have shape (B, n + 1, T), got {tuple(getattr(tape, 'shape', ()))}")
    if not isinstance(ctrl, torch.Tensor) or ctrl.dim() < 3:
        raise ValueError("native step: control must be a tensor (B, M, 3) or (n, B, M, 3)")
    b, m, n, dt = tape.shape[0], ctrl.shape[-2], n_att, tape.dtype
    if dt not in (torch.float32, torch.float64):
        raise ValueError(f"native step: the tape has dtype {dt}; expected float32 or float64")
    what = f"B = {b}, N = {n}, M = {m}, {cfg.n} steps"
    _check("the tape", tape, (b, cfg.n + 1, _tape_size(n, m)), dt, what)
    _check("hvu_pos", h, (b, 3), dt, what)
    _check("control", ctrl, _ctrl_shape(cfg, b, m), dt, what)
    if len(grads) != 20:
        raise ValueError(f"native step: expected 20 output gradients, got {len(grads)}")
    k = cfg.n
    shapes = ((b, n, 3), (b, n, 3), (b, n), (b, m, 3), (b, m, 3), (b, m), (b,), (b,), (b, n, 3), (b, n), (b, m), (b,),
              (k, b), (k, b, n), (k, b, m), (k, b), (k, b, n, 3) if cfg.record else None,
              (k, b, m, 3) if cfg.record else None, (k, b) if cfg.log_hazard else None,
              (k, b, n) if cfg.log_hazard else None)
    for name, g, shape in zip(_GRAD_NAMES, grads, shapes):
        if g is not None:
            _check(f"the gradient of {name}", g, shape, dt, what)
    return b, n, m


def _forward(cfg: _Cfg, ins: list, every: int) -> list[torch.Tensor]:
    """The C forward on detached inputs (checked here); returns its 24 outputs (the tape last)."""
    b, n, m = check_step_inputs(cfg, ins)
    x = ins[0]
    steps = cfg.n
    e = lambda *shape: x.new_empty(shape)  # noqa: E731
    bb = lambda *shape: torch.empty(shape, dtype=torch.bool)  # noqa: E731
    tsz = _tape_size(n, m)
    n_entries = (steps + every - 1) // every + (steps % every == 0) if every else 0
    outs = [e(b, n, 3), e(b, n, 3), e(b, n), e(b, m, 3), e(b, m, 3), e(b, m), e(b), e(b),
            bb(b, n), bb(b, m), bb(b), e(b, n, 3), e(b, n), e(b, m), e(b),
            e(steps, b), e(steps, b, n), e(steps, b, m), e(steps, b),
            e(steps, b, n, 3) if cfg.record else e(0), e(steps, b, m, 3) if cfg.record else e(0),
            e(steps, b) if cfg.log_hazard else e(0), e(steps, b, n) if cfg.log_hazard else e(0),
            e(b, n_entries, tsz) if every else e(0)]
    if b == 0:
        return outs
    dims = (ctypes.c_int64 * 10)(b, n, m, steps, cfg.kind, int(cfg.has_w), int(cfg.log_hazard), int(cfg.record),
                                 every, _threads(b, steps, n, m))
    ptrs = (ctypes.c_void_p * (len(ins) + len(outs)))(*(_ptr(t) for t in ins), *(_ptr(t) for t in outs))
    fn = getattr(_library(), "steps_forward" + _suffix(x.dtype))
    if fn(_prm(cfg.p, cfg.mode, x.dtype), dims, ptrs):
        raise MemoryError("native step: out of memory for its work space")
    return outs


def _backward(cfg: _Cfg, tape: torch.Tensor, h: torch.Tensor, ctrl: torch.Tensor, grads: list, n_att: int):
    """The C reverse sweep over one full tape; ``grads``: the 20 output gradients (None: zero).
    Returns the gradients of x v qa s w qd q0 lq0 F la ld lh, ctrl, wseq (None without it)."""
    gs = [None if g is None else g.to(tape.dtype).contiguous() for g in grads]
    b, n, m = check_tape_inputs(cfg, tape, h, ctrl, gs, n_att)
    steps = cfg.n
    e = lambda *shape: tape.new_empty(shape)  # noqa: E731
    outs = [e(b, n, 3), e(b, n, 3), e(b, n), e(b, m, 3), e(b, m, 3), e(b, m), e(b), e(b), e(b, n, 3), e(b, n),
            e(b, m), e(b), torch.empty_like(ctrl), e(steps, b, m, 3) if cfg.has_w else None]
    if b == 0:
        return [o if o is None else o.zero_() for o in outs]
    dims = (ctypes.c_int64 * 10)(b, n, m, steps, cfg.kind, int(cfg.has_w), int(cfg.log_hazard), int(cfg.record),
                                 1, _threads(b, steps, n, m))
    ptrs = (ctypes.c_void_p * 37)(_ptr(tape), _ptr(h), _ptr(ctrl), *(_ptr(g) for g in gs), *(_ptr(o) for o in outs))
    fn = getattr(_library(), "steps_backward" + _suffix(tape.dtype))
    if fn(_prm(cfg.p, cfg.mode, tape.dtype), dims, ptrs):
        raise MemoryError("native step: out of memory for its work space")
    return outs


def _unpack(entry: torch.Tensor, n: int, m: int) -> list[torch.Tensor]:
    """A tape entry (B, T) as the forward's state inputs x v qa s w qd q0 lq0 F la ld lh aa ad ah."""
    b = entry.shape[0]
    o, parts = 0, {}
    for name, size in (("x", 3 * n), ("v", 3 * n), ("qa", n), ("F", 3 * n), ("la", n), ("aa", n), ("s", 3 * m),
                       ("w", 3 * m), ("qd", m), ("ld", m), ("ad", m), ("q0", 1), ("lq0", 1), ("lh", 1), ("ah", 1)):
        parts[name] = entry[:, o : o + size]
        o += size
    c = lambda t, *shape: t.reshape(b, *shape).contiguous()  # noqa: E731
    return [c(parts["x"], n, 3), c(parts["v"], n, 3), c(parts["qa"], n), c(parts["s"], m, 3), c(parts["w"], m, 3),
            c(parts["qd"], m), c(parts["q0"]), c(parts["lq0"]), c(parts["F"], n, 3), c(parts["la"], n),
            c(parts["ld"], m), c(parts["lh"]), c(parts["aa"] != 0, n), c(parts["ad"] != 0, m),
            parts["ah"].reshape(b) != 0]


class _Steps(torch.autograd.Function):
    """n native steps with the reverse sweep as their gradient (first order)."""

    @staticmethod
    def forward(ctx, cfg: _Cfg, x, v, qa, s, w, qd, q0, lq0, F, la, ld, lh, ctrl, wseq, h, aa, ad, ah, draws):
        ins = [t.detach().contiguous() for t in (x, v, qa, s, w, qd, q0, lq0, h, F, la, ld, lh, aa, ad, ah, ctrl,
                                                 wseq, draws)]
        b, n, m = x.shape[0], x.shape[1], s.shape[1]
        per_entry = _tape_size(n, m) * x.element_size() * b
        # checkpoints every K = sqrt(n) steps when the whole tape is over budget (2 sqrt(n) entries held)
        every = 1 if per_entry * (cfg.n + 1) <= TAPE_BUDGET_BYTES else max(2, math.ceil(math.sqrt(cfg.n)))
        outs = _forward(cfg, ins, every)
        ctx.cfg, ctx.every, ctx.n_att = cfg, every, n
        ctx.save_for_backward(outs[-1], ins[8], ins[16], ins[17], ins[18])
        ctx.mark_non_differentiable(outs[8], outs[9], outs[10])
        return tuple(outs[:-1])

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *g):
        cfg, every, n_att = ctx.cfg, ctx.every, ctx.n_att
        tape, h, ctrl, wseq, draws = ctx.saved_tensors
        # the output gradients in the C order: state (8), E (4), histories (4), records (2), hazards (2)
        final = [g[i] for i in range(8)] + [g[i] for i in range(11, 15)]
        hist = [g[i] for i in range(15, 23)]
        if not cfg.record:
            hist[4] = hist[5] = None
        if not cfg.log_hazard:
            hist[6] = hist[7] = None
        if every == 1:
            res = _backward(cfg, tape, h, ctrl, final + hist, n_att)
            g_ctrl, g_w = res[12], res[13]
            state_grads = res[:12]
        else:  # checkpointed: re-run every segment from its saved state, last segment first
            n_steps, m = cfg.n, ctrl.shape[-2]
            g_ctrl = torch.zeros_like(ctrl)
            g_w = ctrl.new_zeros(n_steps, *ctrl.shape[-3:]) if cfg.has_w else None
            carried = final
            for j in reversed(range((n_steps + every - 1) // every)):
                k0, k1 = j * every, min(n_steps, (j + 1) * every)
                seg = _Cfg(cfg.p, cfg.mode, k1 - k0, cfg.kind, cfg.has_w, cfg.log_hazard, cfg.record)
                st = _unpack(tape[:, j], n_att, m)
                c = ctrl if cfg.kind == 0 else ctrl[k0:k1].contiguous()
                w_seg = wseq[k0:k1].contiguous() if cfg.has_w else wseq
                d = draws[k0:k1].contiguous() if draws.numel() else draws
                x, v, qa, s, w, qd, q0, lq0, F, la, ld, lh, aa, ad, ah = st
                outs = _forward(seg, [x, v, qa, s, w, qd, q0, lq0, h, F, la, ld, lh, aa, ad, ah, c, w_seg, d], 1)
                hs = [None if t is None else t[k0:k1] for t in hist]
                res = _backward(seg, outs[-1], h, c, carried + hs, n_att)
                carried = res[:12]
                if cfg.kind == 0:
                    g_ctrl += res[12]
                else:
                    g_ctrl[k0:k1] = res[12]
                if cfg.has_w:
                    g_w[k0:k1] = res[13]
            state_grads = carried
        need = ctx.needs_input_grad
        out = [None] + [gr if need[i + 1] else None for i, gr in enumerate(state_grads)]
        out += [g_ctrl if need[13] else None, g_w if cfg.has_w and need[14] else None]
        return (*out, None, None, None, None, None)


@dataclass(frozen=True)
class Extras:
    """What n native steps give besides the new state: the histories of t_1 .. t_n (time major)
    and, when asked, the positions there and the log-space hazards of t_0 .. t_{n-1}'s steps."""

    hvu_q: torch.Tensor  # (n, B)
    attacker_q: torch.Tensor  # (n, B, N)
    defender_q: torch.Tensor  # (n, B, M)
    hvu_log_q: torch.Tensor  # (n, B)
    attacker_pos: torch.Tensor | None  # (n, B, N, 3)
    defender_pos: torch.Tensor | None  # (n, B, M, 3)
    hvu_log_hazard: torch.Tensor | None  # (n, B): log of the HVU's hazard increment of each step
    attacker_log_hazard: torch.Tensor | None  # (n, B, N)


def draws(keys: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, n: int, k: int,
          dtype: torch.dtype) -> torch.Tensor:
    """The P0 uniforms of steps ``step`` .. ``step + n - 1``, (n, B, k): :func:`swarm_env.sim.rng.uniform`'s
    (those of the torch step, :func:`swarm_env.sim.physics.advance`), in one call."""
    b = keys.shape[0]
    steps = (step[None, :] + torch.arange(n, device=step.device)[:, None]).reshape(-1)
    return rng.uniform(keys.repeat(n), episode.repeat(n), rng.STREAM_P0, steps, k, dtype).view(n, b, k)


def advance(p: Params, mode: str, st, ev: Evaluation, *, keys: torch.Tensor, episode: torch.Tensor, n: int = 1,
            u: torch.Tensor | None = None, s_seq: torch.Tensor | None = None, w_seq: torch.Tensor | None = None,
            log_hazard: bool = False, record: bool = False):
    """n steps of the model from state ``st`` (a :class:`~swarm_env.sim.state.SimState`) with its
    evaluation ``ev``, natively (what n calls of :func:`swarm_env.sim.physics.advance` compute).

    Args:
        p, mode: physics constants and mode; keys, episode: (B,) the engagements' P0 counters.
        u: (B, M, 3) accelerations held for the n steps, or (n, B, M, 3) one per step; None is zero.
        s_seq: instead, the prescribed positions at t_1 .. t_n, (n, B, M, 3); ``w_seq`` optionally
            their velocities (default: the finite difference over each step).
        log_hazard: also the log-space hazards of each step (``Extras.hvu_log_hazard`` ...).
        record: also the positions at t_1 .. t_n.

    Returns:
        (the state at t_n, its evaluation, :class:`Extras`). Differentiable (first order) in every
        float input except the HVU's position: the state, the evaluation, u / s_seq / w_seq.

    Raises:
        ValueError / TypeError: an argument of the wrong shape, dtype or device (before any C call).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"native step: n must be a positive int (steps), got {n!r}")
    if mode not in _MODES:
        raise ValueError(f"native step: mode must be one of {sorted(_MODES)}, got {mode!r}")
    if s_seq is not None:
        kind, ctrl = 2, s_seq
    elif u is None:
        kind, ctrl = 0, torch.zeros_like(st.defender_pos)
    else:
        kind, ctrl = (1 if u.dim() == 4 else 0), u
    cfg = _Cfg(p, mode, n, kind, w_seq is not None, bool(log_hazard), bool(record))
    wseq = w_seq if w_seq is not None else st.attacker_pos.new_empty(0)
    args = (st.attacker_pos, st.attacker_vel, st.attacker_q, st.defender_pos, st.defender_vel, st.defender_q,
            st.hvu_q, st.hvu_log_q, ev.force, ev.log_att, ev.log_def, ev.log_hvu, ctrl, wseq)
    named = (*zip(_IN_NAMES[:8], args[:8]), ("hvu_pos", st.hvu_pos), *zip(_IN_NAMES[9:13], args[8:12]),
             ("attacker_alive", st.attacker_alive), ("defender_alive", st.defender_alive), ("hvu_alive", st.hvu_alive),
             ("control", ctrl), ("defender_vel sequence", wseq))
    for name, t in named:
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"native step: {name} must be a tensor, got {type(t).__name__}")
    if st.hvu_pos.requires_grad and torch.is_grad_enabled():
        raise ValueError("native step: the HVU's position is not differentiated here; detach hvu_pos or use "
                         "the torch step (use_native_step(False))")
    k = 1 + st.attacker_pos.shape[1] + st.defender_pos.shape[1]
    dr = draws(keys, episode, st.step, n, k, st.attacker_pos.dtype) if mode == "P0" else st.attacker_pos.new_empty(0)
    if torch.is_grad_enabled() and any(t.requires_grad for t in args):
        outs = _Steps.apply(cfg, *args, st.hvu_pos, st.attacker_alive, st.defender_alive, st.hvu_alive, dr)
    else:
        ins = [t.detach().contiguous() for t in (*args[:8], st.hvu_pos, *args[8:12], st.attacker_alive,
                                                 st.defender_alive, st.hvu_alive, ctrl, wseq, dr)]
        outs = _forward(cfg, ins, 0)
    x, v, qa, s, w, qd, q0, lq0, aa, ad, ah, F, la, ld, lh = outs[:15]
    step = st.step + n
    new = type(st)(t=step.to(st.t.dtype) * p.dt, step=step, attacker_pos=x, attacker_vel=v, attacker_q=qa,
                   attacker_alive=aa, defender_pos=s, defender_vel=w, defender_q=qd, defender_alive=ad,
                   hvu_pos=st.hvu_pos, hvu_q=q0, hvu_alive=ah, hvu_log_q=lq0)
    extras = Extras(outs[15], outs[16], outs[17], outs[18], outs[19] if record else None, outs[20] if record else None,
                    outs[21] if log_hazard else None, outs[22] if log_hazard else None)
    return new, Evaluation(F, la, ld, lh), extras


def log_hazards(p: Params, mode: str, x: torch.Tensor, s: torch.Tensor, h: torch.Tensor, e_att: torch.Tensor,
                e_def: torch.Tensor, attacker_alive: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`swarm_env.sim.kernels.hazards.log_hazards` of one configuration in C (no autograd): the
    step's own hazards, (log_hvu (B,), log_att (B, N)); P3 sets dropped attackers' (``attacker_alive``
    False) to LOG_ZERO as the rollout does."""
    if mode not in _MODES:
        raise ValueError(f"native step: mode must be one of {sorted(_MODES)}, got {mode!r}")
    if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[2] != 3 or not isinstance(s, torch.Tensor) \
            or s.dim() != 3:
        raise ValueError("native step: x must have shape (B, N, 3) and s (B, M, 3)")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"native step: x has dtype {x.dtype}; expected float32 or float64")
    b, n, m = x.shape[0], x.shape[1], s.shape[1]
    alive = torch.ones_like(e_att) if attacker_alive is None else attacker_alive
    if isinstance(alive, torch.Tensor) and alive.dtype == torch.bool:
        alive = alive.to(x.dtype)
    ins = [t.detach().contiguous() if isinstance(t, torch.Tensor) else t for t in (x, s, h, e_att, e_def, alive)]
    what = f"B = {b}, N = {n}, M = {m}"
    for name, t, shape in zip(("x", "s", "h", "e_att", "e_def", "attacker_alive"), ins,
                              ((b, n, 3), (b, m, 3), (b, 3), (b, n), (b, m), (b, n))):
        _check(name, t, shape, x.dtype, what)
    lh, la = x.new_empty(b), x.new_empty(b, n)
    if b == 0:
        return lh, la
    fn = getattr(_library(), "hazards" + _suffix(x.dtype))
    if fn(_prm(p, mode, x.dtype), b, n, m, *(t.data_ptr() for t in ins), lh.data_ptr(), la.data_ptr()):
        raise MemoryError("native step: out of memory for its work space")
    return lh, la
