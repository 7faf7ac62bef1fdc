"""Upper bounds on every size the command line and the configs take, checked before anything is allocated.

Two kinds of bound:

* **Fixed sanity bounds** (:data:`FIXED`): torch threads and sweep workers at most 4 x the cores,
  a Bernstein order of at most 64, frames of at most 8192 x 8192 pixels, seeds below 2**63,
  iteration counts of at most 10,000,000 ... A size above one is refused when the argument is
  parsed (``--threads 100000``), or when a config is read.
* **Memory bounds**, from this machine's memory (:func:`machine_memory`: the physical memory, or
  the cgroup's limit when that is smaller) and an estimate of what a run allocates for the size:
  the batch's state and recorded history (``--runs``, ``--heldout-layouts``, ``eval.episodes``),
  an autograd tape through the engagement (``optimize --layouts``, ``apg.layouts``), observations
  and rollout or replay buffers (``n_envs``, ``algo_kwargs.n_steps``, ``buffer_size``), a network's
  weights with their gradient and Adam's two moments (``policy.net_arch``), the frames of an
  animation (``render --size``). Checked as soon as the scenario is known, before the simulator is
  built.

A refused size is a :class:`SizeError` (a ValueError, so the command line prints it as one line and
exits with code 2) that names the argument, the bound and, for memory, the estimate::

    --runs 1000000000000: would need ~475 PiB for the batch (this machine has 23.5 GiB); at most 52,000

The estimates are lower bounds measured on this project's own runs (peak resident memory of
``small_20v5`` and ``paper_100v25`` in float32: 16 bytes per recorded agent-step of a rollout, about
440 bytes per agent of working memory, 24 bytes per agent-step of an optimiser's tape), so a refused
size never fits; an accepted size close to its bound may still run out of memory.
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["FIXED", "SEED_MAX", "SizeError", "check_count", "check_memory", "check_train_config", "config_label",
           "fmt_bytes", "machine_memory", "max_threads", "network_bytes", "obs_dim", "rollout_bytes", "step_bytes",
           "tape_bytes"]


class SizeError(ValueError):
    """A size above its bound (one line: the argument, the bound, the memory estimate)."""


def max_threads() -> int:
    """The bound on ``--threads`` and ``--workers``: 4 x the cores of this machine."""
    return 4 * (os.cpu_count() or 1)


SEED_MAX = 2**63 - 1
#: the fixed bounds (inclusive): sizes whose cost is time, or that no machine needs more of
FIXED: dict[str, int] = {
    "order": 64,  # Bernstein order: the basis and the projection grow with n^2 .. n^3; 15 is the paper's
    "iters": 10_000_000,  # optimiser iterations, training iterations and rounds
    "frame_side": 8192,  # pixels per side of an animation frame
    "max_frames": 10_000,  # frames of an HTML replay
    "fps": 240,
    "jobs": 1_000_000,  # jobs of one sweep (grid x points x variants x replicates)
    "retries": 100,
    "blends": 1_000,
    "budget": 1_000,  # swarm demo --budget
    "timesteps": 10**13,  # SB3 timesteps
}


def machine_memory() -> int:
    """Bytes of memory this process may use: the physical memory, or the cgroup's limit if smaller."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not POSIX: /proc/meminfo, else no bound from memory
        total = _meminfo_total() or 2**62
    for f in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(f).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < total:
            total = int(text)
    return int(total)


def _meminfo_total() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def fmt_bytes(n: float) -> str:
    """``23.5 GiB``, ``475 PiB``: three significant digits, binary units."""
    units = ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB", "YiB")
    i = 0
    while n >= 1024 and i < len(units) - 1:
        n /= 1024
        i += 1
    return f"{n:.0f} {units[i]}" if n >= 100 or i == 0 else f"{n:.3g} {units[i]}"


def _fmt_int(v: int) -> str:
    return f"{v:,}"


def check_count(label: str, value: int, hi: int, lo: int | None = None, unit: str = "") -> None:
    """``lo <= value <= hi``, else a :class:`SizeError` naming ``label`` (``--order 100000``, ``dagger.rounds 1e9``)."""
    if lo is not None and value < lo:
        raise SizeError(f"{label}: at least {_fmt_int(lo)}{unit}")
    if value > hi:
        raise SizeError(f"{label}: at most {_fmt_int(hi)}{unit}")


def check_memory(label: str, value: int, per_item: float, what: str, fixed: float = 0.0, unit: str = "",
                 fix: str = "make the scenario smaller (fewer agents, a shorter t_final)") -> None:
    """Refuse ``value`` items of ``per_item`` bytes each (plus ``fixed``) when that exceeds this machine's memory.

    ``label``: the argument as given (``--runs 1000000000000``, ``--set n_envs=1e8``); ``what``: what the
    memory is for ("the batch"); ``unit``: after the bound (" layouts"); ``fix``: what to do when not
    even one item fits.
    """
    mem = machine_memory()
    need = fixed + value * per_item
    if need <= mem:
        return
    bound = int((mem - fixed) // per_item) if per_item > 0 and mem > fixed else 0
    head = f"{label}: would need ~{fmt_bytes(need)} for {what} (this machine has {fmt_bytes(mem)})"
    if bound < 1:
        raise SizeError(f"{head}; not even one fits: {fix}")
    raise SizeError(f"{head}; at most {_fmt_int(_round_down(bound))}{unit}")


def _round_down(v: int) -> int:
    """Two significant digits, rounded down (a bound is a round number, and an estimate)."""
    if v < 100:
        return v
    p = 10 ** (int(math.log10(v)) - 1)
    return v // p * p


# -- estimates -------------------------------------------------------------------------------------
def _agents(sc: Any) -> int:
    return int(sc.n_attackers) + int(sc.n_defenders)


def rollout_bytes(sc: Any, itemsize: int = 4, record_positions: bool = False) -> float:
    """Bytes per engagement of a recorded rollout of ``sc`` (``Simulator.rollout``): the survival
    history of every step (Q of the HVU and every agent, held twice while it is stacked, and read back
    in float64) and the working memory of a step; with ``record_positions`` also every position."""
    steps = int(sc.n_steps) + 1
    a = _agents(sc)
    out = steps * (a + 2) * (2 * itemsize + 8) + 110 * a * itemsize
    if record_positions:
        out += 2 * steps * a * 3 * itemsize
    return float(out)


def step_bytes(sc: Any, itemsize: int = 4) -> float:
    """Bytes per engagement of a simulator that steps without recording (an environment's batch)."""
    return float(110 * _agents(sc) * itemsize)


def tape_bytes(sc: Any, itemsize: int = 4, per_step_extra: float = 0.0) -> float:
    """Bytes per engagement of a rollout differentiated end to end (the optimiser's, APG's): the tape of
    every step's state (``per_step_extra``: a policy's activations) and the recorded history."""
    steps = int(sc.n_steps) + 1
    return steps * (6 * (_agents(sc) + 2) * itemsize + per_step_extra) + rollout_bytes(sc, itemsize)


def network_bytes(n_in: int, arch: list[int], n_out: int, copies: int = 2) -> float:
    """Bytes of ``copies`` MLPs ``n_in -> arch -> n_out`` (float32 weights, gradients, Adam's two moments)."""
    sizes = [int(n_in), *map(int, arch), int(n_out)]
    params = sum(a * b + b for a, b in itertools.pairwise(sizes))
    return float(copies * params * 4 * 4)


_OWN, ENTITY = 9, 8  # the observation's own features and the features per seen entity (swarm_env.envs.observations)


def obs_dim(k_attackers: int, k_defenders: int, plan: bool = False) -> int:
    """A defender's observation size (:class:`swarm_env.envs.observations.ObservationSpec`; a plan's features
    add a few)."""
    return _OWN + ENTITY * (int(k_attackers) + int(k_defenders)) + (12 if plan else 0)


# -- a training config ---------------------------------------------------------------------------
def config_label(key: str, value: Any, overrides: list[str] | None) -> str:
    """How a config value was given: ``--set n_envs=1e8`` when a ``--set`` gave ``key``, else ``n_envs 100000000``."""
    for item in overrides or []:
        k, _, v = item.partition("=")
        if k.strip() == key:
            return f"--set {k.strip()}={v.strip()}"
    return f"{key} {value}"


def check_train_config(cfg: Any, sc: Any, overrides: list[str] | None = None) -> None:
    """Every size of a training config against its bound, before an environment is built.

    ``cfg``: a :class:`train.config.TrainConfig`; ``sc``: its scenario; ``overrides``: the ``--set``
    items (a refused size names the ``--set`` that gave it).
    """
    def label(key: str, value: Any) -> str:
        return config_label(key, value, overrides)

    m = int(sc.n_defenders)
    shared = cfg.layout == "shared"
    o_dim = obs_dim(cfg.env.k_attackers, cfg.env.k_defenders, cfg.policy.plan_lookahead is not None) if shared \
        else 2 + ENTITY * _agents(sc)
    a_dim = 3 if shared else 3 * m
    arch = list(cfg.policy.net_arch)
    widths = sum(arch) or 1
    net = network_bytes(o_dim, arch, a_dim, copies=5 if cfg.algo in ("sac", "td3") else 2)
    check_memory(label("policy.net_arch", arch), 1, net, "the networks' weights, gradients and Adam moments",
                 fix="choose fewer or narrower layers")
    check_memory(label("eval.episodes", cfg.eval.episodes), cfg.eval.episodes, rollout_bytes(sc),
                 "the evaluation batch", fixed=net)
    kw = cfg.algo_kwargs
    if cfg.algo in ("ppo", "sac", "td3"):
        check_count(label("total_timesteps", cfg.total_timesteps), cfg.total_timesteps, FIXED["timesteps"])
        slots = m if shared else 1
        per_env = step_bytes(sc) + slots * ((o_dim + a_dim) * 4 * 6 + widths * 4 * 4)
        check_memory(label("n_envs", cfg.n_envs), cfg.n_envs, per_env, "the environments' batch", fixed=net)
        if cfg.algo == "ppo":
            n_steps = int(kw.get("n_steps", 2048))
            check_memory(label("algo_kwargs.n_steps", n_steps), n_steps, cfg.n_envs * slots * (o_dim + 2 * a_dim + 6) * 4,
                         "the rollout buffer", fixed=net)
        else:
            size = int(kw.get("buffer_size", 1_000_000))
            check_memory(label("algo_kwargs.buffer_size", size), size, (2 * o_dim + a_dim + 3) * 4, "the replay buffer",
                         fixed=net)
        batch = int(kw.get("batch_size", 64 if cfg.algo == "ppo" else 256))
        check_memory(label("algo_kwargs.batch_size", batch), batch, (o_dim + 6 * widths) * 4,
                     "a minibatch's activations", fixed=net)
        if cfg.pretrain is not None:
            n = cfg.pretrain.decisions
            check_memory(label("pretrain.decisions", n), n, cfg.n_envs * slots * (o_dim + a_dim) * 4 * 2,
                         "the demonstrations", fixed=net)
    elif cfg.algo == "apg":
        check_count(label("apg.iterations", cfg.apg.iterations), cfg.apg.iterations, FIXED["iters"])
        check_memory(label("apg.layouts", cfg.apg.layouts), cfg.apg.layouts, tape_bytes(sc, per_step_extra=m * widths * 12),
                     "the differentiated rollouts", fixed=net, unit=" layouts")
    elif cfg.algo == "dagger" and cfg.dagger is not None:
        d = cfg.dagger
        check_count(label("dagger.rounds", d.rounds), d.rounds, FIXED["iters"])
        decisions = max(1, int(sc.n_steps) // max(1, cfg.env.action_repeat or round(0.5 / float(sc.dt))))
        labels = d.rounds * decisions * m * (o_dim + a_dim) * 4
        check_memory(label("dagger.runs", d.runs), d.runs, rollout_bytes(sc) + labels,
                     "the rounds' engagements and their labels", fixed=net)
