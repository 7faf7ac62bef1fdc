"""swarm_env: batched simulator and environments for adversarial swarm engagements with attrition."""

from .physics import Params
from .scenario import MODES, Scenario, ScenarioError, available_scenarios, load_scenario
from .simulator import Controller, Rollout, SimState, Simulator, initial_layout

__all__ = [
    "MODES",
    "Controller",
    "Params",
    "Rollout",
    "Scenario",
    "ScenarioError",
    "SimState",
    "Simulator",
    "available_scenarios",
    "initial_layout",
    "load_scenario",
]
__version__ = "0.1.0"
