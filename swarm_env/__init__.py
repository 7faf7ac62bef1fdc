"""swarm_env: batched simulator and environments for adversarial swarm engagements with attrition."""

from .hvu_defense_v0 import parallel_env
from .observations import ObservationSpec, defender_observations, global_state
from .physics import Params
from .registration import ENV_ID, register_envs
from .scenario import MODES, Scenario, ScenarioError, available_scenarios, load_scenario
from .simulator import Controller, Rollout, SimState, Simulator, initial_layout, layout_set

register_envs()

__all__ = [
    "ENV_ID",
    "MODES",
    "Controller",
    "ObservationSpec",
    "Params",
    "Rollout",
    "Scenario",
    "ScenarioError",
    "SimState",
    "Simulator",
    "available_scenarios",
    "defender_observations",
    "global_state",
    "initial_layout",
    "layout_set",
    "load_scenario",
    "parallel_env",
    "register_envs",
]
__version__ = "0.1.0"
