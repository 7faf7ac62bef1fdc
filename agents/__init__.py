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

The heuristics are imported on first use (:func:`swarm_env._compat.lazy`), so ``import agents`` (and
``agents.spec``, which the training configs read) costs no torch import.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from swarm_env import _compat

from .registry import available_names, register_name, register_resolver, resolve_controller

__getattr__, __dir__ = _compat.lazy(__name__, {"GreedyPursuit": "agents.heuristics",
                                               "RandomController": "agents.heuristics",
                                               "ScreenFormation": "agents.heuristics"}, globals())

if TYPE_CHECKING:
    from .heuristics import GreedyPursuit, RandomController, ScreenFormation

__all__ = ["GreedyPursuit", "RandomController", "ScreenFormation", "available_names", "register_name", "register_resolver",
           "resolve_controller"]

# the old module path, for one release (a DeprecationWarning on import)
_compat.alias({"agents.apg": ("agents.feedback",)})

def _heuristic(name: str):
    def build(scenario):
        from . import heuristics

        return getattr(heuristics, name)()

    return build


register_name("greedy", _heuristic("GreedyPursuit"))
register_name("screen", _heuristic("ScreenFormation"))
register_name("random", _heuristic("RandomController"))  # uniform random accelerations (a baseline)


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
