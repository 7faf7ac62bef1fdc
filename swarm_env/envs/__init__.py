"""The RL faces of the simulator: PettingZoo (parallel and AEC), Gymnasium, an SB3 VecEnv.

``observations`` (batched observation builders), ``episode`` (the engagement core every face
shares: reset, decision, reward, termination), ``hvu_defense_v0`` (the PettingZoo ParallelEnv,
defenders are the agents, and its AEC view), ``gym_env`` (one centralised Gymnasium env),
``vec_env`` (Stable-Baselines3's VecEnv over the batched simulator), ``wrappers`` and
``registration`` (the ids). Public names are imported on first use.
"""

from typing import TYPE_CHECKING

from .. import _compat
from .registration import ENV_ID, register_envs

_PUBLIC = {
    "HVUDefenseGymEnv": "swarm_env.envs.gym_env",
    "HVUDefenseVecEnv": "swarm_env.envs.vec_env",
    "KeepDeadDefenders": "swarm_env.envs.wrappers",
    "ObservationSpec": "swarm_env.envs.observations",
    "defender_observations": "swarm_env.envs.observations",
    "env": "swarm_env.envs.hvu_defense_v0",
    "global_state": "swarm_env.envs.observations",
    "hvu_defense_v0": "swarm_env.envs.hvu_defense_v0",
    "make_vec_env": "swarm_env.envs.vec_env",
    "parallel_env": "swarm_env.envs.hvu_defense_v0",
}
__getattr__, __dir__ = _compat.lazy(__name__, _PUBLIC, globals())

if TYPE_CHECKING:
    from . import hvu_defense_v0
    from .gym_env import HVUDefenseGymEnv
    from .hvu_defense_v0 import env, parallel_env
    from .observations import ObservationSpec, defender_observations, global_state
    from .vec_env import HVUDefenseVecEnv, make_vec_env
    from .wrappers import KeepDeadDefenders

__all__ = ["ENV_ID", "HVUDefenseGymEnv", "HVUDefenseVecEnv", "KeepDeadDefenders", "ObservationSpec",
           "defender_observations", "env", "global_state", "hvu_defense_v0", "make_vec_env", "parallel_env",
           "register_envs"]
