"""Controller resolution: turn a user's ``--controller`` spec into a controller object.

``resolve_controller(spec, scenario)`` tries the registered resolvers in order; each is a
function ``(spec, scenario) -> controller | None`` (None: "not mine"). Built in:

* ``"stationary"``: :class:`agents.base.StationaryController`;
* a path to a trajectory file written by ``swarm optimize`` (``.npz``, or a run folder holding
  ``trajectory.npz``): :class:`agents.trajectory.TrajectoryController` (open loop);
* ``plan:PATH`` — the same plan tracked with feedback: :class:`agents.tracking.PlanTracker`;
* ``mpc:PATH`` or ``mpc`` (no plan: each engagement starts from its best heuristic guess) —
  receding-horizon re-planning from that plan: :class:`agents.mpc.RecedingHorizonController`.

Options follow a ``?`` as ``key=value`` pairs joined by ``&`` (values read as YAML), e.g.
``mpc:runs/opt?replan_every=5&iters=3`` or ``plan:runs/opt/trajectory.npz?omega=0.5``.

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

from swarm_env.sim.scenario import Scenario

__all__ = ["available_names", "register_name", "register_resolver", "resolve_controller", "split_options"]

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


def split_options(spec: str) -> tuple[str, dict[str, Any]]:
    """``"mpc:run?iters=3&replan_every=2.5"`` -> ``("mpc:run", {"iters": 3, "replan_every": 2.5})``."""
    import yaml

    head, sep, query = spec.partition("?")
    opts: dict[str, Any] = {}
    if sep:
        for item in query.split("&"):
            key, eq, value = item.partition("=")
            if not eq or not key.strip():
                raise ValueError(f"controller {spec!r}: options after '?' are key=value pairs joined by '&', got {item!r}")
            try:
                opts[key.strip()] = yaml.safe_load(value)
            except yaml.YAMLError:
                raise ValueError(f"controller {spec!r}: option {key.strip()!r} has an unreadable value {value!r}") from None
    return head, opts


def _load_plan(spec: str, scenario: Scenario | None):
    """The :class:`BernsteinTrajectory` at ``spec`` (an ``.npz`` or a run folder holding one), or None."""
    path = Path(spec)
    if path.is_dir() and (path / "trajectory.npz").exists():
        path = path / "trajectory.npz"
    if path.suffix != ".npz" or not path.exists():
        return None, path
    from .bernstein import BernsteinTrajectory

    traj = BernsteinTrajectory.load(path)
    if scenario is not None and traj.n_defenders != scenario.n_defenders:
        raise ValueError(f"{path}: trajectory has {traj.n_defenders} defenders, scenario {scenario.name!r} has "
                         f"{scenario.n_defenders}")
    if scenario is not None and abs(traj.t_final - scenario.t_final) > 1e-9:
        raise ValueError(f"{path}: trajectory spans t_final = {traj.t_final:g}, scenario {scenario.name!r} "
                         f"t_final = {scenario.t_final:g}")
    return traj, path


def _trajectory_file(spec: str, scenario: Scenario | None) -> Any:
    traj, path = _load_plan(spec, scenario)
    if traj is None:
        return None
    from .trajectory import TrajectoryController

    ctrl = TrajectoryController(traj)
    ctrl.source = str(path)
    return ctrl


def _with_options(cls, spec: str, opts: dict[str, Any], *args: Any) -> Any:
    import inspect

    allowed = [p for p in inspect.signature(cls).parameters if p != "plan"]
    bad = sorted(set(opts) - set(allowed))
    if bad:
        raise ValueError(f"controller {spec!r}: unknown option(s) {bad}; {cls.__name__} takes {allowed}")
    return cls(*args, **opts)


def _closed_loop_plan(spec: str, scenario: Scenario | None) -> Any:
    """``plan:PATH`` (tracking) and ``mpc[:PATH]`` (receding-horizon re-planning)."""
    head, opts = split_options(spec)
    kind, colon, arg = head.partition(":")
    if kind not in ("plan", "mpc") or (kind == "plan" and not colon):
        return None
    traj = None
    if arg:
        traj, _ = _load_plan(arg, scenario)
        if traj is None:
            raise FileNotFoundError(f"controller {spec!r}: no trajectory file or `swarm optimize` run folder at {arg!r}")
    if kind == "plan":
        from .tracking import PlanTracker

        ctrl = _with_options(PlanTracker, spec, opts, traj)
    else:
        from .mpc import RecedingHorizonController

        ctrl = _with_options(RecedingHorizonController, spec, opts, traj)
    ctrl.source = spec
    return ctrl


def _stationary(scenario: Scenario | None) -> Any:
    from .base import StationaryController

    return StationaryController()


register_name("stationary", _stationary)
register_resolver(_by_name)
register_resolver(_closed_loop_plan)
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
    raise ValueError(f"unknown controller {s!r}: give one of {available_names()}, a trajectory file (.npz) or run "
                     "folder written by `swarm optimize`, plan:PATH, mpc[:PATH] or a `swarm train` run folder")
