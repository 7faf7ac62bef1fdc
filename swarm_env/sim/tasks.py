"""Task distributions: procedurally generated engagements, with disjoint training and held-out draws.

A *task* is a distribution over engagements (SMACv2's lesson: fixed scenarios reward open-loop
policies that condition on time alone; generated ones evaluated on unseen draws separate the
controllers). It names a base scenario (dynamics and weapons) and ranges for what varies::

    name: paper_100v25
    scenario: paper_100v25          # the base scenario (any field not varied below)
    attackers: [90, 110]            # a number or [lo, hi] (integers: uniform on lo..hi)
    defenders: 25
    azimuth: [-30, 30]              # approach direction of the swarm, degrees (uniform)
    elevation: [-10, 20]
    distance: [35, 45]              # of the swarm's centre from the HVU
    spread: [8, 12]                 # side of the swarm's cube
    defender_radius: 8              # defenders on a cap of this radius around the HVU ...
    defender_cap_angle: 60          # ... of this half-angle (degrees) ...
    defender_facing: sector         # ... centred on the sector's centre ("sector": the defence
                                    # does not know the draw's approach) or on it ("approach")
    params: {lambda_a: [0.04, 0.06], sigma_d: 2.0}   # any other scenario field: a number or [lo, hi]
    overrides: {t_final: 60}        # fixed scenario fields

A *draw* of a task is named by two seeds: ``param_seed`` (every sampled number above) and
``layout_seed`` (the positions: the simulator's own seeded layout of the drawn scenario, so
the layout construction stays the simulator's). Seeds come from the two disjoint ranges of
:mod:`swarm_env.sim.rng`: training draws from [TRAINING_LAYOUT_BASE, HELDOUT_LAYOUT_BASE),
held-out draws from [HELDOUT_LAYOUT_BASE, ...). A draw knows its split (``TaskDraw.heldout``);
everything that fits a controller to draws (training, DAgger, robust plans) takes them through
:func:`training_only`, which refuses a held-out draw: nothing that builds a controller can get
one. An open-loop plan *per draw* is not fitted to draws: it is the controller's response to
one engagement's initial state, like a re-planning controller's, and its compute is reported as
per-draw compute.

Physics stays in the simulator: a draw is a :class:`~swarm_env.sim.scenario.Scenario` and an
initial layout (:func:`~swarm_env.sim.simulator.initial_layout`), nothing more.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import rng
from .scenario import Scenario, load_scenario

__all__ = ["Task", "TaskDraw", "TaskError", "draw_seeds", "parse_seed_list", "training_only"]


class TaskError(ValueError):
    """An invalid task: the message names the field and what is allowed."""


_KNOWN = {"name", "scenario", "attackers", "defenders", "azimuth", "elevation", "distance", "spread",
          "defender_radius", "defender_cap_angle", "defender_facing", "params", "overrides", "note"}
_VARIED = {"n_attackers", "n_defenders", "attacker_direction", "attacker_distance", "attacker_spread",
           "defender_radius", "defender_cap_angle"}


def _range(task: str, field: str, value: Any, integer: bool = False, lo_bound: float | None = None) -> tuple[float, float]:
    """A number or [lo, hi] as (lo, hi), checked."""
    if isinstance(value, bool) or value is None:
        raise TaskError(f"task {task!r}: {field}: expected a number or [lo, hi], got {value!r}")
    if isinstance(value, (int, float)):
        lo = hi = value
    elif isinstance(value, (list, tuple)) and len(value) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        lo, hi = value
    else:
        raise TaskError(f"task {task!r}: {field}: expected a number or [lo, hi], got {value!r}")
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise TaskError(f"task {task!r}: {field}: need finite lo <= hi, got [{lo}, {hi}]")
    if integer and not (lo.is_integer() and hi.is_integer()):
        raise TaskError(f"task {task!r}: {field}: expected whole numbers, got [{lo}, {hi}]")
    if lo_bound is not None and lo < lo_bound:
        raise TaskError(f"task {task!r}: {field}: must be >= {lo_bound:g}, got {lo:g}")
    return lo, hi


def _direction(azimuth_deg: float, elevation_deg: float) -> tuple[float, float, float]:
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


@dataclass(frozen=True)
class TaskDraw:
    """One engagement of a task: its scenario and its seeds (the positions: :meth:`layout`)."""

    task: str
    param_seed: int
    layout_seed: int
    scenario: Scenario
    defender_axis: tuple[float, float, float]
    values: dict[str, Any]

    @property
    def heldout(self) -> bool:
        return rng.is_heldout_layout(self.layout_seed)

    @property
    def label(self) -> str:
        return f"p{self.param_seed}-l{self.layout_seed}"

    def layout(self, dtype=None):
        """(attackers (N, 3), defenders (M, 3)) of this draw, from the simulator's seeded layout."""
        import torch

        from .simulator import initial_layout

        dtype = torch.float32 if dtype is None else dtype
        att, dfd = initial_layout(self.scenario, self.layout_seed, dtype=dtype)
        if tuple(self.scenario.attacker_direction) != tuple(self.defender_axis):
            dfd = initial_layout(self.scenario.replace(attacker_direction=self.defender_axis), self.layout_seed,
                                 dtype=dtype)[1]
        return att, dfd

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.task, "label": self.label, "param_seed": self.param_seed, "layout_seed": self.layout_seed,
                "heldout": self.heldout, "values": self.values}


class Task:
    """A distribution over engagements (module docstring); ``Task.from_dict(data, suite=...)``."""

    def __init__(self, data: dict[str, Any], suite: str = "") -> None:
        if not isinstance(data, dict):
            raise TaskError(f"a task must be a mapping of fields, got {type(data).__name__}")
        name = data.get("name")
        if not isinstance(name, str) or not name:
            raise TaskError("task: 'name' (a non-empty string) is required")
        unknown = sorted(set(data) - _KNOWN)
        if unknown:
            raise TaskError(f"task {name!r}: unknown field(s) {unknown}; allowed: {sorted(_KNOWN)}")
        self.name, self.suite, self.note = name, suite, str(data.get("note", ""))
        overrides = dict(data.get("overrides") or {})
        params = dict(data.get("params") or {})
        clash = sorted((set(overrides) | set(params)) & (_VARIED | {"mode", "name"}))
        if clash:
            raise TaskError(f"task {name!r}: set {clash} through the task's own fields (attackers, defenders, azimuth, "
                            "distance, ...), not params/overrides")
        try:
            self.base = load_scenario(data.get("scenario", "small_20v5"), **overrides).replace(mode="P0")
        except ValueError as exc:
            raise TaskError(f"task {name!r}: scenario/overrides: {exc}") from None
        b = self.base
        self.attackers = _range(name, "attackers", data.get("attackers", b.n_attackers), True, 1)
        self.defenders = _range(name, "defenders", data.get("defenders", b.n_defenders), True, 0)
        self.azimuth = _range(name, "azimuth", data.get("azimuth", 0.0))
        self.elevation = _range(name, "elevation", data.get("elevation", 0.0))
        if not (-90 <= self.elevation[0] and self.elevation[1] <= 90):
            raise TaskError(f"task {name!r}: elevation: must lie in [-90, 90] degrees, got {list(self.elevation)}")
        self.distance = _range(name, "distance", data.get("distance", b.attacker_distance), lo_bound=0)
        self.spread = _range(name, "spread", data.get("spread", b.attacker_spread), lo_bound=0)
        self.defender_radius = _range(name, "defender_radius", data.get("defender_radius", b.defender_radius), lo_bound=0)
        self.defender_cap_angle = _range(name, "defender_cap_angle", data.get("defender_cap_angle", b.defender_cap_angle))
        self.defender_facing = data.get("defender_facing", "sector")
        if self.defender_facing not in ("sector", "approach"):
            raise TaskError(f"task {name!r}: defender_facing: 'sector' or 'approach', got {self.defender_facing!r}")
        self.params = {}
        for key, v in params.items():
            if key not in Scenario.model_fields:
                raise TaskError(f"task {name!r}: params.{key}: not a scenario field")
            self.params[key] = _range(name, f"params.{key}", v, isinstance(getattr(b, key), int) and not isinstance(getattr(b, key), bool))
        self.data = dict(data)
        for end in (0, 1):  # every corner of the ranges must be a valid scenario
            try:
                self._scenario({k: r[end] for k, r in self._ranges().items()})
            except ValueError as exc:
                raise TaskError(f"task {name!r}: the {'lower' if end == 0 else 'upper'} ends of the ranges do not make a "
                                f"valid scenario: {exc}") from None

    def _ranges(self) -> dict[str, tuple[float, float]]:
        return {"attackers": self.attackers, "defenders": self.defenders, "azimuth": self.azimuth,
                "elevation": self.elevation, "distance": self.distance, "spread": self.spread,
                "defender_radius": self.defender_radius, "defender_cap_angle": self.defender_cap_angle,
                **{f"params.{k}": v for k, v in self.params.items()}}

    def _scenario(self, v: dict[str, float]) -> Scenario:
        fields = {k.removeprefix("params."): val for k, val in v.items() if k.startswith("params.")}
        return self.base.replace(
            name=f"{self.name}", n_attackers=int(v["attackers"]), n_defenders=int(v["defenders"]),
            attacker_direction=_direction(v["azimuth"], v["elevation"]), attacker_distance=v["distance"],
            attacker_spread=v["spread"], defender_radius=v["defender_radius"], defender_cap_angle=v["defender_cap_angle"],
            **fields)

    @property
    def sector_axis(self) -> tuple[float, float, float]:
        return _direction(0.5 * sum(self.azimuth), 0.5 * sum(self.elevation))

    def _key(self) -> int:
        return zlib.crc32(f"{self.suite}/{self.name}".encode())

    def draw(self, param_seed: int, layout_seed: int) -> TaskDraw:
        """The draw named by its two seeds (both training or both held-out)."""
        for what, s in (("param_seed", param_seed), ("layout_seed", layout_seed)):
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < rng.TRAINING_LAYOUT_BASE:
                raise TaskError(f"{what}: task draws use seeds >= {rng.TRAINING_LAYOUT_BASE} (training below "
                                f"{rng.HELDOUT_LAYOUT_BASE}, held-out from it), got {s!r}")
        if rng.is_heldout_layout(int(param_seed)) != rng.is_heldout_layout(int(layout_seed)):
            raise TaskError(f"a draw's param_seed ({param_seed}) and layout_seed ({layout_seed}) must both be training "
                            f"seeds (< {rng.HELDOUT_LAYOUT_BASE}) or both held-out seeds")
        g = np.random.default_rng([self._key(), int(param_seed)])
        values: dict[str, Any] = {}
        for k, (lo, hi) in self._ranges().items():  # a fixed order: one draw per range, always
            u = float(g.random())
            integer = k in ("attackers", "defenders") or (k.startswith("params.") and isinstance(
                getattr(self.base, k.removeprefix("params.")), int))
            values[k] = int(lo + math.floor(u * (hi - lo + 1))) if integer else lo + u * (hi - lo)
        sc = self._scenario(values)
        axis = self.sector_axis if self.defender_facing == "sector" else tuple(sc.attacker_direction)
        return TaskDraw(self.name, int(param_seed), int(layout_seed), sc, tuple(float(a) for a in axis), values)

    def training_draws(self, n: int, offset: int = 0) -> list[TaskDraw]:
        """``n`` training draws (seeds from :func:`swarm_env.sim.rng.training_layout_seeds`)."""
        seeds = rng.training_layout_seeds(n, offset=offset)
        return [self.draw(s, s) for s in seeds]

    def heldout_draws(self, n: int, offset: int = 0) -> list[TaskDraw]:
        """The held-out draws ``offset .. offset + n - 1`` (never used to fit anything)."""
        if n < 1 or offset < 0:
            raise TaskError(f"heldout draws: need n >= 1 and offset >= 0, got n={n}, offset={offset}")
        seeds = rng.heldout_layout_seeds(offset + n)[offset:]
        return [self.draw(s, s) for s in seeds]

    def draws(self, param_seeds: Sequence[int], layout_seeds: Sequence[int]) -> list[TaskDraw]:
        """Draws zipped from two seed lists (a list of length 1 is repeated against the other)."""
        p, q = list(param_seeds), list(layout_seeds)
        if not p or not q:
            raise TaskError("draws: give at least one param seed and one layout seed")
        if len(p) != len(q) and 1 not in (len(p), len(q)):
            raise TaskError(f"draws: {len(p)} param seeds and {len(q)} layout seeds: give lists of the same length, "
                            "or one seed for one of them")
        n = max(len(p), len(q))
        p, q = (p * n if len(p) == 1 else p), (q * n if len(q) == 1 else q)
        return [self.draw(a, b) for a, b in zip(p, q)]

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "base": self.base.name, "ranges": {k: list(v) for k, v in self._ranges().items()},
                "defender_facing": self.defender_facing, "bodies": [int(self.attackers[0] + self.defenders[0]),
                                                                    int(self.attackers[1] + self.defenders[1])],
                "note": self.note}


def training_only(draws: Iterable[TaskDraw], who: str) -> list[TaskDraw]:
    """The gate of everything that fits a controller to draws: refuses any held-out draw."""
    out = list(draws)
    bad = [d.label for d in out if not isinstance(d, TaskDraw) or d.heldout]
    if bad:
        raise TaskError(f"{who}: held-out draws {bad[:5]} cannot be used to build a controller; use Task.training_draws")
    return out


def parse_seed_list(text: str, what: str = "seeds") -> list[int]:
    """``"1000000-1000004,1000010"`` -> the seeds (ranges inclusive), for the command line."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo, hi = int(a), int(b)
                if hi < lo or hi - lo > 100_000:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise TaskError(f"{what}: expected seeds like 1000000-1000004,1000010 (ranges inclusive, at most 100001 "
                            f"long), got {part!r}") from None
    if not out:
        raise TaskError(f"{what}: no seeds in {text!r}")
    return out


def draw_seeds(n: int, offset: int = 0) -> list[int]:
    """The held-out seeds of draws ``offset .. offset + n - 1`` (the benchmark's default draws)."""
    return rng.heldout_layout_seeds(offset + n)[offset:]
