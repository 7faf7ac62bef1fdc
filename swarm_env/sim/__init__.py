"""The engine: scenarios, the model's laws, the batched state and step, the simulator, its kernels.

``scenario`` (the typed, validated scenario) -> ``model`` (derived constants and scalar laws) ->
``kernels`` (pair evaluation back-ends behind one interface) -> ``physics`` (mode rules and the
velocity-Verlet step) -> ``simulator`` (the batch, its seeds, reset, step, rollout);
``compilation`` compiles decisions; ``rng`` is the counter-based randomness; ``reference`` an
independent float64 NumPy implementation the tests compare with; ``stats`` survival curves and
intervals.
"""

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
