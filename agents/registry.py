"""Controller resolution: turn a user's ``--controller`` spec into a controller object.

``resolve_controller(spec, scenario)`` tries the registered resolvers in order; each is a
function ``(spec, scenario) -> controller | None`` (None: "not mine"). Built in:

* ``"stationary"``: :class:`agents.base.StationaryController`;
* a path to a trajectory file written by ``swarm optimize`` (``.npz``, or a run folder holding
  ``trajectory.npz``): :class:`agents.trajectory.TrajectoryController`.

To add a kind (heuristics, RL models ...), write a resolver and register it::

    from agents.registry import register_resolver

    @register_resolver
    def _my_kind(spec, scenario):
        if not spec.startswith("pursuit"):
            return None
        return PursuitController(scenario)

or register a plain name with ``register_name("pursuit", lambda scenario: PursuitController(scenario))``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarm_env import Scenario

from .base import StationaryController

__all__ = ["available_names", "register_name", "register_resolver", "resolve_controller"]

Resolver = Callable[[str, Scenario | None], Any]
_NAMES: dict[str, Callable[[Scenario | None], Any]] = {}
_RESOLVERS: list[Resolver] = []


def register_name(name: str, factory: Callable[[Scenario | None], Any]) -> None:
    """Register a controller by plain name: ``factory(scenario)`` builds it."""
    _NAMES[name] = factory


def register_resolver(fn: Resolver) -> Resolver:
    """Register a resolver ``(spec, scenario) -> controller | None`` (usable as a decorator)."""
    _RESOLVERS.append(fn)
    return fn


def available_names() -> list[str]:
    return sorted(_NAMES)


def _by_name(spec: str, scenario: Scenario | None) -> Any:
    factory = _NAMES.get(spec)
    return None if factory is None else factory(scenario)


def _trajectory_file(spec: str, scenario: Scenario | None) -> Any:
    path = Path(spec)
    if path.is_dir() and (path / "trajectory.npz").exists():
        path = path / "trajectory.npz"
    if path.suffix != ".npz" or not path.exists():
        return None
    from .bernstein import BernsteinTrajectory
    from .trajectory import TrajectoryController

    traj = BernsteinTrajectory.load(path)
    if scenario is not None and traj.n_defenders != scenario.n_defenders:
        raise ValueError(f"{path}: trajectory has {traj.n_defenders} defenders, scenario {scenario.name!r} has "
                         f"{scenario.n_defenders}")
    ctrl = TrajectoryController(traj)
    ctrl.source = str(path)
    return ctrl


register_name("stationary", lambda scenario: StationaryController())
register_resolver(_by_name)
register_resolver(_trajectory_file)


def resolve_controller(spec: Any, scenario: Scenario | None = None) -> Any:
    """A controller from ``spec``: a registered name, a trajectory file / run folder, or a controller.

    Raises:
        ValueError: nothing recognises ``spec`` (the message lists the known names);
        FileNotFoundError: ``spec`` looks like a path that does not exist.
    """
    if not isinstance(spec, (str, Path)):
        if callable(spec):
            return spec
        raise ValueError(f"cannot make a controller from {type(spec).__name__}")
    s = str(spec)
    for fn in _RESOLVERS:
        ctrl = fn(s, scenario)
        if ctrl is not None:
            return ctrl
    if any(ch in s for ch in "/\\") or s.endswith(".npz"):
        raise FileNotFoundError(f"controller {s!r}: no such trajectory file or run folder")
    raise ValueError(f"unknown controller {s!r}: give one of {available_names()} or a trajectory file (.npz) "
                     "written by `swarm optimize`")
