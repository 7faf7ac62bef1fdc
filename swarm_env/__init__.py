"""swarm_env: batched simulator and environments for adversarial swarm engagements with attrition.

Rooms: :mod:`swarm_env.sim` (the engine: scenario, model, kernels, physics, simulator),
:mod:`swarm_env.envs` (PettingZoo, Gymnasium and SB3 faces), :mod:`swarm_env.viz` (frames, replays,
plots), :mod:`swarm_env.files` and :mod:`swarm_env.validation` (safe files, input rules). The names
below are the public API; they are imported on first use, so ``import swarm_env`` (which registers
the environment ids with Gymnasium and PettingZoo) does not import torch.
"""

from typing import TYPE_CHECKING

from . import _compat
from .envs.registration import ENV_ID, register_envs

_PUBLIC = {
    "Controller": "swarm_env.sim.simulator",
    "MODES": "swarm_env.sim.scenario",
    "ObservationSpec": "swarm_env.envs.observations",
    "Params": "swarm_env.sim.model",
    "Rollout": "swarm_env.sim.state",
    "Scenario": "swarm_env.sim.scenario",
    "ScenarioError": "swarm_env.sim.scenario",
    "SimState": "swarm_env.sim.state",
    "Simulator": "swarm_env.sim.simulator",
    "available_scenarios": "swarm_env.sim.scenario",
    "defender_observations": "swarm_env.envs.observations",
    "global_state": "swarm_env.envs.observations",
    "hvu_defense_v0": "swarm_env.envs.hvu_defense_v0",
    "initial_layout": "swarm_env.sim.simulator",
    "layout_set": "swarm_env.sim.simulator",
    "load_scenario": "swarm_env.sim.scenario",
    "parallel_env": "swarm_env.envs.hvu_defense_v0",
}
__getattr__, __dir__ = _compat.lazy(__name__, _PUBLIC, globals())

if TYPE_CHECKING:  # what the lazy names are, for type checkers and IDEs
    from .envs import hvu_defense_v0
    from .envs.hvu_defense_v0 import parallel_env
    from .envs.observations import ObservationSpec, defender_observations, global_state
    from .sim.model import Params
    from .sim.scenario import MODES, Scenario, ScenarioError, available_scenarios, load_scenario
    from .sim.simulator import Controller, initial_layout, layout_set
    from .sim.state import Rollout, SimState

# PettingZoo's convention: the environment module is importable as swarm_env.hvu_defense_v0 (public)
_compat.alias({"swarm_env.hvu_defense_v0": ("swarm_env.envs.hvu_defense_v0",)}, quiet=True)
# the module paths of the flat layout, for one release (a DeprecationWarning on import)
_compat.alias({
    "swarm_env.physics": ("swarm_env.sim.model", "swarm_env.sim.kernels", "swarm_env.sim.kernels.torch_pairs"),
    "swarm_env.simulator": ("swarm_env.sim.simulator", "swarm_env.sim.compilation"),
    "swarm_env.scenario": ("swarm_env.sim.scenario",),
    "swarm_env.rng": ("swarm_env.sim.rng",),
    "swarm_env.reference": ("swarm_env.sim.reference",),
    "swarm_env.stats": ("swarm_env.sim.stats",),
    "swarm_env.compiled": ("swarm_env.sim.compilation", "swarm_env.sim.kernels.compiled", "swarm_env.sim.kernels"),
    "swarm_env.native": ("swarm_env.sim.kernels.native",),
    "swarm_env.neighbors": ("swarm_env.sim.kernels.neighbors",),
    "swarm_env.observations": ("swarm_env.envs.observations",),
    "swarm_env.episode": ("swarm_env.envs.episode",),
    "swarm_env.gym_env": ("swarm_env.envs.gym_env",),
    "swarm_env.vec_env": ("swarm_env.envs.vec_env",),
    "swarm_env.wrappers": ("swarm_env.envs.wrappers",),
    "swarm_env.registration": ("swarm_env.envs.registration",),
    "swarm_env.render": ("swarm_env.viz.render",),
    "swarm_env.replay": ("swarm_env.viz.replay",),
    "swarm_env.plots": ("swarm_env.viz.plots",),
})

register_envs()

__all__ = ["ENV_ID", "MODES", "Controller", "ObservationSpec", "Params", "Rollout", "Scenario", "ScenarioError",
           "SimState", "Simulator", "available_scenarios", "defender_observations", "global_state", "hvu_defense_v0",
           "initial_layout", "layout_set", "load_scenario", "parallel_env", "register_envs"]
__version__ = "0.1.0"
