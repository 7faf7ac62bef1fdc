"""Typed, validated engagement scenarios.

A :class:`Scenario` holds every number of the model in ``MODEL.md`` under the flat field names
of its field table (``n_attackers``, ``alpha_cohesion``, ``lambda_a``, ...), plus the initial
layout. Scenarios load from YAML by name (``configs/scenarios/NAME.yaml``) or by path, and take
keyword overrides::

    >>> from swarm_env import load_scenario
    >>> sc = load_scenario("small_20v5", mode="P0", dt=0.1)
    >>> sc.n_steps
    600

Every invalid value raises :class:`ScenarioError` (a ``ValueError``) naming the field, the
value and what is allowed. Numbers written in YAML as ``1e-3`` (which PyYAML reads as strings)
are accepted as numbers.
"""

from __future__ import annotations

import importlib.resources
import math
import os
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "MODES",
    "Scenario",
    "ScenarioError",
    "available_scenarios",
    "config_root",
    "load_scenario",
    "scenario_dir",
]

MODES = ("P0", "P1", "P2", "P3")
_MAX_AGENTS = 1_000_000


class ScenarioError(ValueError):
    """An invalid scenario: the message names the field, the value and what is allowed."""


def _number(value: Any) -> Any:
    """Coerce YAML number strings (``"1e-3"``) to float; reject booleans for numeric fields."""
    if isinstance(value, bool):
        raise ValueError("a boolean is not a number")
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError as exc:
            raise ValueError(f"{value!r} is not a number") from exc
    return value


def _integer(value: Any) -> Any:
    value = _number(value)
    if isinstance(value, float):
        if not value.is_integer():
            raise ValueError(f"{value!r} is not a whole number")
        return int(value)
    return value


def _vector3(value: Any) -> Any:
    if isinstance(value, str):
        raise ValueError("expected a list of 3 numbers")
    try:
        items = list(value)
    except TypeError as exc:
        raise ValueError("expected a list of 3 numbers") from exc
    if len(items) != 3:
        raise ValueError(f"expected 3 numbers, got {len(items)}")
    out = tuple(float(_number(v)) for v in items)
    if not all(math.isfinite(v) for v in out):
        raise ValueError("all 3 numbers must be finite")
    if max(abs(v) for v in out) > _LIMIT:
        raise ValueError(f"each of the 3 numbers must be between {-_LIMIT:g} and {_LIMIT:g}")
    return out


def _bounded(lo: float, hi: float, what: str) -> Any:
    """A finite float in [lo, hi]; outside, the error names the range and what the field is.

    The bounds are physical sanity, not modelling choices: beyond them the float arithmetic of the
    simulator overflows or divides by zero (gains, rates, lengths and speeds above 1e6 in model
    units; length scales below 1e-6), long before any meaningful engagement.
    """

    def check(v: float) -> float:
        if not lo <= v <= hi:
            raise ValueError(f"must be between {lo:g} and {hi:g} ({what})")
        return v

    return Annotated[float, BeforeValidator(_number), Field(allow_inf_nan=False), AfterValidator(check)]


_LIMIT = 1e6  # largest gain, rate, length, speed or acceleration (model units)
_SMALLEST = 1e-6  # smallest length scale, acceleration or time step
_MAX_T_FINAL = 1e5
_MAX_STEPS = 10_000_000
Gain = _bounded(0.0, _LIMIT, "a gain or rate >= 0")
Length = _bounded(_SMALLEST, _LIMIT, "a length scale > 0")
Extent = _bounded(0.0, _LIMIT, "a distance >= 0")
Accel = _bounded(_SMALLEST, _LIMIT, "an acceleration or speed > 0")
Duration = _bounded(_SMALLEST, _MAX_T_FINAL, "seconds > 0")
TimeStep = _bounded(_SMALLEST, 100.0, "seconds > 0")
Vec3 = Annotated[tuple[float, float, float], BeforeValidator(_vector3)]


class Scenario(BaseModel):
    """One engagement's parameters (MODEL.md); immutable, validated on construction.

    Derived constants (``n_steps``) are computed here and nowhere else.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    name: str = "custom"
    mode: Literal["P0", "P1", "P2", "P3"] = "P2"
    # forces
    n_attackers: Annotated[int, BeforeValidator(_integer), Field(ge=1, le=_MAX_AGENTS)] = 20
    n_defenders: Annotated[int, BeforeValidator(_integer), Field(ge=0, le=_MAX_AGENTS)] = 5
    # attacker swarm (Leonard-Fiorelli)
    alpha_cohesion: Gain = 0.5
    d0: Length = 1.0
    d1: Length = 6.0
    alpha_repulsion: Gain = 6.0
    s0: Length = 3.0
    k_leader: Gain = 5.0
    damping: Gain = 5.0
    attacker_max_accel: Accel = 10.0
    r_min: Length = 0.05
    # weapons
    lambda_a: Gain = 0.05
    sigma_a: Length = 2.0
    lambda_d: Gain = 0.1
    sigma_d: Length = 3.0
    # defenders
    defender_max_accel: Accel = 1.0
    defender_max_speed: Accel | None = None
    # time
    t_final: Duration = 60.0
    dt: TimeStep = 0.05
    # P3 threshold
    survival_threshold: Annotated[float, BeforeValidator(_number), Field(gt=0, lt=1)] = 0.5
    # HVU and initial layout
    hvu_pos: Vec3 = (0.0, 0.0, 0.0)
    attacker_distance: Extent = 40.0
    attacker_spread: Extent = 10.0
    attacker_direction: Vec3 = (1.0, 0.0, 0.0)
    defender_radius: Extent = 8.0
    defender_cap_angle: Annotated[float, BeforeValidator(_number), Field(gt=0, le=180)] = 60.0
    # numerics of the pairwise evaluation (how, not what: swarm_env.sim.kernels.evaluate)
    interaction: Literal["auto", "all_pairs", "neighbor"] = "auto"
    """Pair path: "all_pairs" (every pair, the reference, O((N + M)^2)), "neighbor" (cell lists,
    O(N + M) at constant density, swarm_env.sim.kernels.neighbors) or "auto" (neighbour path from
    swarm_env.sim.kernels.NEIGHBOR_MIN_AGENTS agents N + M on)."""
    kernel_tolerance: Annotated[float, BeforeValidator(_number), Field(gt=0, le=1e-2)] = 1e-6
    """Neighbour path: pairs whose damage kernel Phi is below this are neglected (a rate error of
    at most lambda * kernel_tolerance per neglected pair; bound in swarm_env.sim.kernels.neighbors)."""
    neighbor_skin: Extent = 1.0
    """Neighbour path: Verlet skin (length); pair lists are reused until an agent moves skin / 2."""
    compile_kernel: bool = False
    """All-pairs path: run the pairwise kernel through torch.compile (eager fallback with a warning)."""

    @model_validator(mode="after")
    def _check_consistency(self) -> Scenario:
        worst = max(self.lambda_a, self.lambda_d)
        if worst * self.dt > 1.0:
            raise ValueError(
                f"max(lambda_a, lambda_d) * dt = max({self.lambda_a}, {self.lambda_d}) * {self.dt}"
                f" = {worst * self.dt:g} > 1: a survival factor 1 - lambda * Phi * dt would go"
                " negative; lower dt or lambda_a / lambda_d so that max(lambda) * dt <= 1"
            )
        steps = self.t_final / self.dt
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps) or round(steps) < 1:
            raise ValueError(
                f"t_final / dt = {self.t_final} / {self.dt} = {steps:g} is not a positive whole "
                "number of steps; choose t_final as a multiple of dt"
            )
        if steps > _MAX_STEPS:
            raise ValueError(
                f"t_final / dt = {self.t_final} / {self.dt} = {steps:g} physics steps, more than {_MAX_STEPS:,}; "
                "raise dt or lower t_final"
            )
        if sum(v * v for v in self.attacker_direction) < 1e-12:
            raise ValueError("attacker_direction = (0, 0, 0) has no direction; give a non-zero vector")
        return self

    # -- derived ---------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Number of physics steps from t = 0 to ``t_final``."""
        return round(self.t_final / self.dt)

    def replace(self, **overrides: Any) -> Scenario:
        """A copy with fields replaced (validated like construction)."""
        return _build({**self.model_dump(), **overrides}, source=f"scenario {self.name!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for vectors), as written to ``config.yaml`` / JSON."""
        out = self.model_dump()
        for key in ("hvu_pos", "attacker_direction"):
            out[key] = list(out[key])
        return out

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str], **overrides: Any) -> Scenario:
        """Load from a YAML file (a mapping of field names), then apply ``overrides``."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ScenarioError(f"{path}: not valid YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise ScenarioError(f"{path}: expected a mapping of scenario fields, got {type(data).__name__}")
        data.setdefault("name", path.stem)
        return _build({**data, **overrides}, source=str(path))


def _format_errors(exc: ValidationError, source: str) -> str:
    lines = []
    for err in exc.errors():
        field = ".".join(str(p) for p in err["loc"]) or "scenario"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            close = _close_field(field)
            hint = f"; did you mean {close!r}?" if close else ""
            lines.append(f"unknown field {field!r}{hint} (known fields: {', '.join(Scenario.model_fields)})")
        elif err["loc"]:
            lines.append(f"field {field!r} = {err.get('input')!r}: {msg}")
        else:
            lines.append(msg)
    return f"invalid scenario ({source}):\n  " + "\n  ".join(lines)


def _close_field(name: str) -> str | None:
    import difflib

    hits = difflib.get_close_matches(name, list(Scenario.model_fields), n=1, cutoff=0.6)
    return hits[0] if hits else None


def _build(data: dict[str, Any], source: str) -> Scenario:
    try:
        return Scenario(**data)
    except ValidationError as exc:
        raise ScenarioError(_format_errors(exc, source)) from None


def config_root() -> Path:
    """Folder of the shipped named configs (``scenarios/``, ``train/``, ``experiments/``).

    The copy inside the installed package, ``swarm_env/configs`` (a wheel or a non-editable
    install ships the repository's ``configs/`` there as package data, see ``setup.py``), found
    through :mod:`importlib.resources`; else the checkout's ``configs/`` next to the package (a
    clone or an editable install, where the repository's folder is the only copy).
    """
    shipped = importlib.resources.files("swarm_env") / "configs"
    if shipped.is_dir():
        return Path(str(shipped))
    return Path(__file__).resolve().parents[2] / "configs"  # swarm_env/sim/scenario.py -> the checkout


def scenario_dir() -> Path:
    """Folder of the named scenarios: ``$SWARM_SCENARIO_DIR`` (a user's own folder of YAMLs) or
    the shipped ``scenarios/`` of :func:`config_root`."""
    env = os.environ.get("SWARM_SCENARIO_DIR")
    if env:
        return Path(env)
    return config_root() / "scenarios"


def available_scenarios() -> list[str]:
    """Names of the scenarios in :func:`scenario_dir`."""
    return sorted(p.stem for p in scenario_dir().glob("*.yaml"))


def load_scenario(spec: str | os.PathLike[str] | Scenario | dict[str, Any] | None = None, **overrides: Any) -> Scenario:
    """Resolve a scenario from a name, a YAML path, a dict or a Scenario, then apply overrides.

    Args:
        spec: ``"small_20v5"`` (a file in :func:`scenario_dir`), a path to a YAML file, a mapping of
            fields, an existing :class:`Scenario`, or ``None`` for the defaults.
        **overrides: any scenario field, e.g. ``mode="P0"``.
    """
    if isinstance(spec, Scenario):
        return spec.replace(**overrides) if overrides else spec
    if spec is None:
        return _build(dict(overrides), source="defaults")
    if isinstance(spec, dict):
        return _build({**spec, **overrides}, source="mapping")
    path = Path(spec)
    named = scenario_dir() / f"{spec}.yaml"
    # a name is a shipped scenario unless it is a path to a file: a folder of that name (a run folder
    # called like the scenario) never shadows it
    if path.is_dir() and not (named.is_file() and len(path.parts) == 1):
        raise ScenarioError(f"scenario {str(path)!r} is a directory, expected a YAML file or a scenario name")
    if path.suffix in (".yaml", ".yml") or path.is_file():
        if not path.exists():
            raise ScenarioError(f"scenario file {str(path)!r} does not exist")
        return Scenario.from_yaml(path, **overrides)
    if not named.exists():
        raise ScenarioError(
            f"unknown scenario {str(spec)!r}: give a YAML path or one of {available_scenarios()}"
        )
    return Scenario.from_yaml(named, **overrides)
