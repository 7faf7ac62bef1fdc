"""The engine: scenarios, the model's laws, the batched state and step, the simulator, its kernels.

``scenario`` (the typed, validated scenario) -> ``model`` (derived constants and scalar laws) ->
``kernels`` (pair evaluation back-ends behind one interface) -> ``physics`` (mode rules and the
velocity-Verlet step) -> ``simulator`` (the batch, its seeds, reset, step, rollout);
``compilation`` compiles decisions; ``rng`` is the counter-based randomness; ``reference`` an
independent float64 NumPy implementation the tests compare with; ``stats`` survival curves and
intervals.

The names below are imported on first use (:func:`swarm_env._compat.lazy`), so ``swarm_env.sim.scenario``
(a scenario loaded and validated) costs no torch import: the command line checks a size against a
scenario before torch is imported.
"""

from typing import TYPE_CHECKING

from .. import _compat

_PUBLIC = {
    "MODES": "swarm_env.sim.scenario",
    "Controller": "swarm_env.sim.simulator",
    "NonFiniteStateError": "swarm_env.sim.simulator",
    "Params": "swarm_env.sim.model",
    "Rollout": "swarm_env.sim.simulator",
    "Scenario": "swarm_env.sim.scenario",
    "ScenarioError": "swarm_env.sim.scenario",
    "SimState": "swarm_env.sim.simulator",
    "Simulator": "swarm_env.sim.simulator",
    "available_scenarios": "swarm_env.sim.scenario",
    "initial_layout": "swarm_env.sim.simulator",
    "layout_set": "swarm_env.sim.simulator",
    "load_scenario": "swarm_env.sim.scenario",
}
__getattr__, __dir__ = _compat.lazy(__name__, _PUBLIC, globals())

if TYPE_CHECKING:  # what the lazy names are, for type checkers and IDEs
    from .model import Params
    from .scenario import MODES, Scenario, ScenarioError, available_scenarios, load_scenario
    from .simulator import Controller, NonFiniteStateError, Rollout, SimState, Simulator, initial_layout, layout_set

__all__ = [
    "MODES",
    "Controller",
    "NonFiniteStateError",
    "Params",
    "Rollout",
    "Scenario",
    "ScenarioError",
    "SimState",
    "Simulator",
    "available_scenarios",
    "initial_layout",
    "layout_set",
    "load_scenario",
]
