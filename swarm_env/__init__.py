"""swarm_env: batched simulator and environments for adversarial swarm engagements with attrition."""

from .physics import Params
from .scenario import MODES, Scenario, ScenarioError, available_scenarios, load_scenario
from .simulator import Controller, Rollout, SimState, Simulator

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
    "load_scenario",
]
__version__ = "0.1.0"
