"""Decision makers behind one controller interface (:mod:`agents.base`).

* :class:`~agents.base.StationaryController` — the paper's unoptimised baseline;
* :class:`~agents.heuristics.GreedyPursuit`, :class:`~agents.heuristics.ScreenFormation` —
  closed-loop heuristics;
* :class:`~agents.trajectory.TrajectoryController` — open-loop Bernstein trajectories
  (:mod:`agents.bernstein`, optimised by :mod:`agents.optimizer`);
* :class:`~agents.policy.PolicyController` — trained Stable-Baselines3 policies;
* :class:`~agents.feedback.APGController` — feedback policies trained through the simulator (``algo: apg``)
  or distilled from a model-based teacher (``algo: dagger``).

:func:`resolve_controller` turns a user's ``--controller`` spec (a name, a trajectory file, a
training run folder or model file) into one of them.
"""

from __future__ import annotations

from pathlib import Path

from swarm_env import _compat

from .heuristics import GreedyPursuit, RandomController, ScreenFormation
from .registry import available_names, register_name, register_resolver, resolve_controller

__all__ = ["GreedyPursuit", "RandomController", "ScreenFormation", "available_names", "register_name", "register_resolver",
           "resolve_controller"]

# the old module path, for one release (a DeprecationWarning on import)
_compat.alias({"agents.apg": ("agents.feedback",)})

register_name("greedy", lambda scenario: GreedyPursuit())
register_name("screen", lambda scenario: ScreenFormation())
register_name("random", lambda scenario: RandomController())  # uniform random accelerations (a baseline)


@register_resolver
def _trained_policy(spec: str, scenario):
    """A ``swarm train`` run folder, or its ``policy.pt`` (or ``model.zip``: read as its sibling policy.pt);
    an ``algo: apg`` or ``algo: dagger`` run gives an :class:`~agents.feedback.APGController`."""
    from .policy import PolicyController, is_run_folder, read_run_config

    p = Path(spec)
    if not p.exists() or not (p.suffix in (".zip", ".pt") or p.is_dir()) or not is_run_folder(p):
        return None
    if read_run_config(p)[2].algo in ("apg", "dagger"):
        from .feedback import APGController

        return APGController.load(p)
    return PolicyController.load(p)
